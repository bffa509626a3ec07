"""PyBullet backend for compodsl: scenes as generated URDF, one `p.DIRECT` client per world.

Takes a backend-neutral `compodsl.scene.Scene` and returns a `PybulletSim`
(the `compodsl.backend.Sim` protocol) or URDF files (`compodsl_pybullet.urdf`).
Every place where Bullet's defaults differ from the core's conventions
(and MuJoCo's) is normalised explicitly, in one place each:

- quaternions: the core's wxyz <-> PyBullet's xyzw (`wxyz_to_xyzw`);
- angles: radians throughout (URDF and PyBullet both use radians);
- inertia: loaded from the file (`URDF_USE_INERTIA_FROM_FILE`);
- damping: Bullet's default linear/angular damping set to 0, and its joint
  damping too (Bullet's is explicit, from the velocity at a call's start);
  the scene's joint damping is applied by the backend before every physics
  step as MuJoCo's Euler integrates it, implicitly (`compodsl_pybullet.damping`),
  so damped arms move as in MuJoCo to rounding;
- joint motors: Bullet's default velocity motors disabled (force 0), so a
  torque actuator is pure torque, as in MuJoCo;
- time: `fixedTimeStep = timestep * substeps` with `numSubSteps = substeps`,
  so one `stepSimulation` is one control step of `substeps` physics steps of
  the scene's timestep, with the torque held over all of them. A scene with
  a damped joint or a position servo steps one call per physics step instead,
  its torques (damping, servo force) recomputed before each;
- position servos: PyBullet's POSITION_CONTROL is a constraint, not MuJoCo's
  PD force; the servo force `kp (target - q) - kv qd`, clipped to the force
  range, is computed here and applied as a torque every physics step;
- rendering: `ER_TINY_RENDERER` (software, headless) with segmentation; a
  scene without lights is lit as MuJoCo's headlight lights it, along the
  camera's axis, without TinyRenderer's specular term (`PybulletSim._light`).
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from compodsl.backend import Capabilities, joint_arrays, scene_elements
from compodsl.envs import OBSERVATIONS
from compodsl.errors import BackendError, Diagnostic
from compodsl.scene import (
    Camera,
    InitialState,
    PlanarBatch,
    Scene,
    SceneElement,
    planar_chain,
    wxyz_to_xyzw,
    xyzw_to_wxyz,
)
from compodsl_pybullet.damping import _ANGLE, _VELOCITY, DampedBody, DampingBatch, _solve
from compodsl_pybullet.quiet import import_pybullet
from compodsl_pybullet.urdf import UrdfLinks, element_urdf

p = import_pybullet()  # `import pybullet`, without its banner in the CLI's output

__all__ = ["PybulletBackend", "PybulletSim"]

# (group, mask) per collision class; a pair collides if (g1 & m2) and (g2 & m1).
NO_BASE_DAMPING = {"linearDamping": 0.0, "angularDamping": 0.0}  # Bullet damps every multibody by default
COLLISION_BITS = {"none": (0, 0), "ground": (1, 4), "robot": (2, 4), "object": (4, 7), "slider": (4, 6)}

# Kinds this backend refuses, with why; everything the core lowers is supported.
REFUSED: dict[str, str] = {
    "kuka_iiwa": "the KUKA gripper robot and its controllers are not lowered to scene primitives yet",
    "mesh_object": "mesh assets are not lowered to scene primitives yet",
    "urdf_object": "pybullet_data URDF objects are not loaded by this backend yet",
    "object_set": "sets of pybullet_data URDF objects are not loaded by this backend yet",
}


class PybulletBackend:
    name = "pybullet"

    def __init__(self) -> None:
        self.capabilities = Capabilities(
            elements=scene_elements(REFUSED), observations=frozenset(OBSERVATIONS),
            features=frozenset({"image", "segmentation", "torque_control", "position_control", "jacobian"}),
        )
        self._tmp = tempfile.TemporaryDirectory(prefix="compodsl-pybullet-")

    def urdfs(self, scene: Scene) -> dict[str, UrdfLinks]:
        return {el.name: element_urdf(scene, el) for el in scene.elements
                if el.body is not None and el.parent is None}

    def build(self, scene: Scene) -> PybulletSim:
        return PybulletSim(scene, self.urdfs(scene), Path(self._tmp.name))

    def export(self, scene: Scene, out: Path) -> list[Path]:
        """One URDF per element (with the OBJ meshes it draws), plus `<world>__scene.json` saying where each goes
        (base pose with xyzw quaternion, fixed base, the URDF load flags) and the
        physics settings, with the stepSimulation calls per control step (one per
        physics step for a damped scene, the torques set before each) and per body
        what the backend sets after loading it (`after_load`: Bullet's base damping,
        joint damping and velocity motors off, each link's friction and collision
        filter) and, for a damped body, its joints' damping, which the backend
        applies before every call as MuJoCo integrates it (`implicitDamping`,
        `PybulletSim._implicit_damping`), and for a robot with position servos their
        force law, clip(kp (clip(target) - q) - kv qd), set as a torque before every call
        (`positionServo`), so the world can be rebuilt with PyBullet alone."""
        out.mkdir(parents=True, exist_ok=True)
        stem = scene.world.replace("/", "_")
        files, bodies = [], []
        state = scene.default_state()
        urdfs = self.urdfs(scene)
        sim = PybulletSim(scene, urdfs, Path(self._tmp.name))  # how the backend sets the world up and steps it
        sim.close()
        for name, u in urdfs.items():
            el = scene.element(name)
            assert el.body is not None
            path = out / f"{stem}__{name}.urdf"
            path.write_text(u.text)
            files.append(path)
            for mesh, text in u.meshes.items():
                if out / mesh not in files:
                    (out / mesh).write_text(text)
                    files.append(out / mesh)
            quat = el.body.quat if el.body.joint is None or el.body.joint.type == "free" else (1.0, 0.0, 0.0, 0.0)
            body = {"element": name, "urdf": path.name, "basePosition": list(state.positions.get(name, el.body.pos)),
                    "baseOrientation": list(wxyz_to_xyzw(quat)), "useFixedBase": u.fixed_base,
                    "flags": "URDF_USE_INERTIA_FROM_FILE", "after_load": sim.after_load[name]}
            damped = next((b for b in sim.damped if b.uid == sim.uids[name]), None)
            if damped is not None:
                body["implicitDamping"] = {"joints": damped.joints, "damping": damped.damping}
            if sim.servo and sim.uids[name] == sim.robot_uid:  # the PD force law the backend applies per call
                body["positionServo"] = {
                    "joints": sim.act_joints, "kp": sim.kp.tolist(), "kv": sim.kv.tolist(),
                    "targetRange": np.stack([sim.act_low, sim.act_high], 1).tolist(),
                    "forceRange": np.stack([sim.force_low, sim.force_high], 1).tolist()}
            bodies.append(body)
        manifest = {"world": scene.world, "gravity": [0.0, 0.0, scene.settings.gravity], **sim.stepping,
                    # stepSimulation calls per control step; a torque is set again before each one
                    # (Bullet clears it after every call), a damped body's damping torque recomputed
                    "callsPerControlStep": sim.calls, "bodies": bodies}
        path = out / f"{stem}__scene.json"
        path.write_text(json.dumps(manifest, indent=2) + "\n")
        return [*files, path]


class PybulletSim:
    """One world in its own PyBullet DIRECT client."""

    def __init__(self, scene: Scene, urdfs: dict[str, UrdfLinks], tmp: Path) -> None:
        self.scene = scene
        self.client = c = p.connect(p.DIRECT)
        s = scene.settings
        self.substeps = s.substeps
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, s.gravity, physicsClientId=c)
        self.servo = any(a.mode == "position" for a in scene.actuators)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=c)
        self.uids: dict[str, int] = {}
        self.links: dict[str, tuple[int, int]] = {}  # body/site name -> (uid, link)
        self.joints: dict[str, tuple[int, int]] = {}
        self.fixed: dict[str, bool] = {}
        self.after_load: dict[str, dict[str, Any]] = {}  # element -> what `_normalise` set on its body
        joint_damping: dict[int, list[float]] = {}  # body -> its movable joints' damping, where any is damped
        seg: dict[tuple[int, int], int] = {}
        index = {e.name: i for i, e in enumerate(scene.elements)}
        for name, u in urdfs.items():
            el = scene.element(name)
            path = tmp / f"{abs(hash(u.text))}.urdf"
            for mesh, text in u.meshes.items():  # content-named: an existing file is this one
                if not (tmp / mesh).exists():
                    (tmp / mesh).write_text(text)
            if not path.exists():
                path.write_text(u.text)
            root = el.body
            assert root is not None
            try:
                uid = p.loadURDF(str(path), basePosition=list(root.pos), baseOrientation=list(wxyz_to_xyzw(
                    root.quat if root.joint is None or root.joint.type == "free" else (1.0, 0.0, 0.0, 0.0))),
                    useFixedBase=u.fixed_base, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
            except p.error as e:
                raise BackendError(Diagnostic("E431", f"PyBullet cannot load element `{name}` of world "
                                              f"`{scene.world}`: {e}", el.span)) from None
            self.uids[name] = uid
            self.fixed[name] = u.fixed_base
            for lname, li in u.links.items():
                self.links[lname] = (uid, li)
            for jname, ji in u.joints.items():
                self.joints[jname] = (uid, ji)
            for li, owner in u.owner.items():
                seg[(uid, li)] = index[owner] + 1
            self.after_load[name], damping = self._normalise(uid, el)
            if any(damping):
                joint_damping[uid] = damping
        self.seg_lut = seg
        robot = scene.robot
        self.robot_uid = self.uids[robot.name] if robot is not None and robot.name in self.uids else -1
        self.robot_joints = [self.joints[j.name][1] for j in (robot.joints if robot is not None else [])]
        acts = scene.actuators
        self.n_ctrl = len(acts)
        self.act_joints = [self.joints[a.joint][1] for a in acts]
        # setJointMotorControlArray's targets and gains, which TORQUE_CONTROL reads none of: passed so
        # that the hot calls are positional, which PyBullet parses in half the time of keywords
        # (docs/backends.md, session 19)
        self._unused = [0.0] * len(acts)
        self.act_low = np.array([a.ctrl_range[0] for a in acts])
        self.act_high = np.array([a.ctrl_range[1] for a in acts])
        self.force_low = np.array([a.force_range[0] for a in acts])
        self.force_high = np.array([a.force_range[1] for a in acts])
        self.kp = np.array([a.kp for a in acts])
        self.kv = np.array([a.kv for a in acts])
        # The state's reads, made at most once per step (`_stale` forgets them):
        # ("link", name) -> (position, velocity, xyzw orientation); ("movable", uid)
        # -> a body's movable joints' (angles, velocities); "joints" -> the robot's.
        self._reads: dict[Any, Any] = {}
        self._movable_joints: dict[int, tuple[list[int], list[int]]] = {}
        # Damped bodies: Bullet's own joint damping is off (`_normalise`); the damping is applied here
        # as MuJoCo's Euler integrates it, implicitly (`_implicit_damping`)
        self.damped = [DampedBody(uid, joints, d, [joints.index(j) for j in self.act_joints] if uid == self.robot_uid
                                  else None, [0.0] * len(joints))
                       for uid, d in joint_damping.items() for joints in [self._movable(uid)[0]]]
        self._robot_damped = any(b.actuated is not None for b in self.damped)
        stepwise = self.servo or bool(self.damped)  # torques recomputed before every physics step
        # stepSimulation calls per control step: one per physics step where torques are recomputed before each
        self.calls = self.substeps if stepwise else 1
        # Bullet's step, also what an export's manifest gives
        self.stepping: dict[str, float | int] = (
            {"fixedTimeStep": s.timestep, "numSubSteps": 0} if stepwise
            else {"fixedTimeStep": s.timestep * self.substeps, "numSubSteps": self.substeps})
        p.setPhysicsEngineParameter(**self.stepping, physicsClientId=c)
        self.root_link = {el.name: el.body.name for el in scene.elements if el.body is not None}
        self.static_pos: dict[str, tuple[float, float, float]] = {}
        self._fault: str | None = None
        # Live state (`compodsl.backend.LiveState`): after every step and reset the
        # robot's joints are read with one call into `_state` (q, qd, then the
        # fingertip's position and velocity once an env asks for them), which the
        # live arrays are views of. Planar arms get the fingertip from planar
        # kinematics on those joint values, in Python floats (no link read).
        n = len(self.robot_joints)
        self.fingertip = robot.fingertip if robot is not None else None
        self._state = np.zeros(2 * n + 6)
        self._live_q, self._live_qd = self._state[:n], self._state[n:2 * n]
        self._live_tip, self._live_tip_vel = self._state[2 * n:2 * n + 3], self._state[2 * n + 3:]
        self._want_tip = False
        self._chain = planar_chain(robot)
        self._norms = (0.0, 0.0)  # |q|, |qd| of the last read, for the fault check

    def _normalise(self, uid: int, el: SceneElement) -> tuple[dict[str, Any], list[float]]:
        """Bullet's defaults off: damping, velocity motors; friction and collision classes from the scene.
        Returns the calls' values, which an export's manifest lists (`after_load`), and the URDF's
        damping of the body's movable joints, which `_implicit_damping` applies."""
        c = self.client
        links: dict[str, dict[str, float | int]] = {}
        motors_off: list[int] = []
        geoms = {}
        assert el.body is not None
        for b in el.body.walk():
            geoms[b.name] = b.geoms
        for m in self.scene.elements:
            if m.parent is not None and m.body is not None:
                for b in m.body.walk():
                    geoms[b.name] = b.geoms
        names = {li: ln for ln, (u, li) in self.links.items() if u == uid}
        for li, ln in names.items():
            gs = [g for g in geoms.get(ln, ()) if g.collision != "none"]
            # Two calls: given linearDamping or angularDamping, changeDynamics silently
            # ignores lateralFriction on every link but the base (pybullet 3.2.7), and
            # the links kept Bullet's default of 0.5. Damping is the multibody's, set once.
            if li == -1:
                p.changeDynamics(uid, li, **NO_BASE_DAMPING, physicsClientId=c)
            friction = gs[0].friction if gs else 1.0
            p.changeDynamics(uid, li, lateralFriction=friction, physicsClientId=c)
            cls = max((g.collision for g in gs), key=lambda k: COLLISION_BITS[k][0], default="none")
            group, mask = COLLISION_BITS[cls]
            p.setCollisionFilterGroupMask(uid, li, group, mask, physicsClientId=c)
            links[str(li)] = {"lateralFriction": friction, "collisionFilterGroup": group, "collisionFilterMask": mask}
        damping: list[float] = []
        for j in range(p.getNumJoints(uid, physicsClientId=c)):
            info = p.getJointInfo(uid, j, physicsClientId=c)
            if info[2] != p.JOINT_FIXED:
                p.setJointMotorControl2(uid, j, p.VELOCITY_CONTROL, force=0.0, physicsClientId=c)
                # Bullet's explicit damping off: `_implicit_damping` applies the URDF's instead
                p.changeDynamics(uid, j, jointDamping=0.0, physicsClientId=c)
                motors_off.append(j)
                damping.append(float(info[6]))
        return ({**NO_BASE_DAMPING, "velocityMotorsOff": motors_off,
                 "jointDampingOff": motors_off if any(damping) else [], "links": links}, damping)

    # -- control
    def reset(self, state: InitialState) -> None:
        c = self.client
        for el in self.scene.bodies:
            if el.name not in self.uids:
                continue
            uid = self.uids[el.name]
            root = el.body
            assert root is not None
            pos = state.positions.get(el.name, root.pos)
            quat = root.quat if root.joint is None or root.joint.type == "free" else (1.0, 0.0, 0.0, 0.0)
            p.resetBasePositionAndOrientation(uid, list(pos), list(wxyz_to_xyzw(quat)), physicsClientId=c)
            p.resetBaseVelocity(uid, [0, 0, 0], [0, 0, 0], physicsClientId=c)
            for j in range(p.getNumJoints(uid, physicsClientId=c)):
                p.resetJointState(uid, j, 0.0, 0.0, physicsClientId=c)
        for jname, q in state.qpos.items():
            uid, j = self.joints[jname]
            p.resetJointState(uid, j, q, 0.0, physicsClientId=c)
        self._stale()
        self._fault = None
        self._refresh()

    def step(self, ctrl: Sequence[float] | np.ndarray) -> None:
        self._advance(ctrl if type(ctrl) is list else list(map(float, ctrl)))
        self._stale()
        self._refresh()

    def _advance(self, tau: list[float]) -> None:
        """One control step of the engine, nothing read back (`step`, and `PybulletBatch`
        for a damped or servo world, which reads every world's joints itself)."""
        c, uid, z = self.client, self.robot_uid, self._unused  # z: the ignored targets and gains
        if self.servo:  # the servo's force and the damping recomputed before every physics step
            target = np.clip(tau, self.act_low, self.act_high)
            for _ in range(self.calls):
                q, qd = self._joint_state(self.act_joints)
                self._physics_step(np.clip(self.kp * (target - q) - self.kv * qd, self.force_low, self.force_high).tolist())
        elif self.damped:  # the damping recomputed before every physics step
            for _ in range(self.calls):
                self._physics_step(tau)
        else:
            if self.n_ctrl:
                p.setJointMotorControlArray(uid, self.act_joints, p.TORQUE_CONTROL, z, z, tau, z, z, c)
            p.stepSimulation(c)

    def _physics_step(self, tau: list[float]) -> None:
        """One stepSimulation of one physics step: the actuators' torques `tau`, and each
        damped body's damping torque as MuJoCo's Euler integrates it (`_implicit_damping`)."""
        c, uid, z = self.client, self.robot_uid, self._unused
        for b in self.damped:
            applied = [0.0] * len(b.joints)
            if b.actuated is not None:  # the robot: its actuators' torques and its damping in one call
                for i, t in zip(b.actuated, tau):
                    applied[i] = t
            total = [a + t for a, t in zip(applied, self._implicit_damping(b, applied))]
            p.setJointMotorControlArray(b.uid, b.joints, p.TORQUE_CONTROL, b.unused, b.unused, total, b.unused,
                                        b.unused, c)
        if self.n_ctrl and not self._robot_damped:
            p.setJointMotorControlArray(uid, self.act_joints, p.TORQUE_CONTROL, z, z, tau, z, z, c)
        p.stepSimulation(c)

    def _implicit_damping(self, body: DampedBody, applied: list[float]) -> list[float]:
        """The damping torque -D v' at the step's end velocity v' = v + h a, where
        (M + h D) a = applied - bias - D v: MuJoCo's Euler step with implicit damping,
        which Bullet's explicit step then reproduces to rounding (`test_damped_arms_move_alike`;
        why, in `compodsl_pybullet.damping`, whose `DampingBatch` solves many worlds' at once)."""
        c, h, d = self.client, self.scene.settings.timestep, body.damping
        states = p.getJointStates(body.uid, body.joints, c)
        q, v = list(map(_ANGLE, states)), list(map(_VELOCITY, states))
        mass = p.calculateMassMatrix(body.uid, q, 0, c)  # positional: (body, q, flags, client)
        bias = p.calculateInverseDynamics(body.uid, q, v, body.unused, 0, c)
        # in Python floats, which the binding takes and gives: for a handful of joints numpy's solve alone
        # costs about what this whole elimination does (8-9 against 5-8 us, session 22)
        system = [[m + h * di if i == j else m for j, m in enumerate(row)] for i, (row, di) in enumerate(zip(mass, d))]
        acc = _solve([f - b - di * vi for f, b, di, vi in zip(applied, bias, d, v)], system)
        return [-di * (vi + h * ai) for di, vi, ai in zip(d, v, acc)]

    def _refresh(self) -> None:
        """Read the robot's joints (one call) into the live arrays; the fingertip too when asked for."""
        if self.robot_uid < 0:
            self._reads["joints"] = (self._live_q, self._live_qd)
            return
        states = p.getJointStates(self.robot_uid, self.robot_joints, self.client)
        q, qd = list(map(_ANGLE, states)), list(map(_VELOCITY, states))
        self._norms = (math.hypot(*q), math.hypot(*qd))
        if self._want_tip:
            self._state[:] = q + qd + self._tip(q, qd)
        else:
            self._state[:len(q) + len(qd)] = q + qd
        self._reads["joints"] = (self._live_q, self._live_qd)

    def _tip(self, q: list[float], qd: list[float]) -> list[float]:
        """Fingertip position and velocity: planar kinematics where the arm is planar, else a link read."""
        if self._chain is None:
            assert self.fingertip is not None
            uid, li = self.links[self.fingertip]
            st = p.getLinkState(uid, li, computeLinkVelocity=1, computeForwardKinematics=1,
                                physicsClientId=self.client)
            return [*st[4], *st[6]]
        return self._chain.fingertip(q, qd)

    def live(self, kind: str, name: str | None = None) -> np.ndarray | None:
        """Arrays refreshed after every `step` and `reset` (`compodsl.backend.LiveState`);
        a batch step (`PybulletBatch`) leaves them stale until this sim's next step."""
        if kind == "joint_positions":
            return self._live_q
        if kind == "joint_velocities":
            return self._live_qd
        if kind in ("site_position", "site_velocity") and name is not None and name == self.fingertip:
            if not self._want_tip:
                self._want_tip = True
                self._refresh()
            return self._live_tip if kind == "site_position" else self._live_tip_vel
        return None

    def faulted(self) -> str | None:
        if self.robot_uid < 0:
            return None
        qn, qdn = self._norms
        if qdn < 1e4 and math.isfinite(qn):
            return None
        q, qd = self._robot_state()
        if not (np.isfinite(q).all() and np.isfinite(qd).all()):
            return "the state has NaN or Inf"
        if np.abs(qd).max(initial=0.0) > 1e4:
            return "joint velocities above 1e4: the simulation diverged"
        return None

    # -- state
    def _joint_state(self, joints: list[int]) -> tuple[np.ndarray, np.ndarray]:
        states = p.getJointStates(self.robot_uid, joints, physicsClientId=self.client)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def _robot_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The robot's joint angles and velocities, read once per step."""
        hit = self._reads.get("joints")
        if hit is None:
            states = p.getJointStates(self.robot_uid, self.robot_joints, physicsClientId=self.client)
            qq = np.array([st[:2] for st in states]).T
            hit = self._reads["joints"] = (qq[0], qq[1])
        return hit

    def qpos(self) -> np.ndarray:
        return self._robot_state()[0].copy()

    def qvel(self) -> np.ndarray:
        return self._robot_state()[1].copy()

    def set_joint_positions(self, q: Sequence[float]) -> None:
        for j, v in zip(self.robot_joints, q, strict=True):
            p.resetJointState(self.robot_uid, j, float(v), 0.0, physicsClientId=self.client)
        self._stale()
        self._refresh()

    def _link(self, name: str) -> tuple[np.ndarray, np.ndarray, Any]:
        """A link's (or a body's base's) world position, velocity and (x, y, z, w) orientation, read once per step."""
        hit = self._reads.get(("link", name))
        if hit is None:
            uid, li = self.links[name]
            if li < 0:
                pos, orn = p.getBasePositionAndOrientation(uid, physicsClientId=self.client)
                vel, _ = p.getBaseVelocity(uid, physicsClientId=self.client)
                hit = (np.array(pos), np.array(vel), orn)
            else:
                s = p.getLinkState(uid, li, computeLinkVelocity=1, computeForwardKinematics=1,
                                   physicsClientId=self.client)
                hit = (np.array(s[4]), np.array(s[6]), s[5])
            self._reads["link", name] = hit
        return hit

    def site_position(self, site: str) -> np.ndarray:
        return self._link(site)[0].copy()

    def site_velocity(self, site: str) -> np.ndarray:
        return self._link(site)[1].copy()

    def _movable(self, uid: int) -> tuple[list[int], list[int]]:
        """A body's non-fixed joints (the order PyBullet's dynamics calls take) and the
        robot's joints' places among them (all of them for another body); looked up once
        per body (the joints never change)."""
        hit = self._movable_joints.get(uid)
        if hit is None:
            c = self.client
            movable = [j for j in range(p.getNumJoints(uid, physicsClientId=c))
                       if p.getJointInfo(uid, j, physicsClientId=c)[2] != p.JOINT_FIXED]
            cols = [movable.index(j) for j in self.robot_joints] if uid == self.robot_uid else list(range(len(movable)))
            hit = self._movable_joints[uid] = (movable, cols)
        return hit

    def _movable_state(self, uid: int) -> tuple[list[float], list[float]]:
        """Angles and velocities of a body's movable joints, read once per step."""
        hit = self._reads.get(("movable", uid))
        if hit is None:
            states = p.getJointStates(uid, self._movable(uid)[0], physicsClientId=self.client)
            hit = self._reads["movable", uid] = ([s[0] for s in states], [s[1] for s in states])
        return hit

    def _stale(self) -> None:
        """Forget the per-step reads: the state moved (a step or a reset)."""
        self._reads = {}

    def site_jacobian(self, site: str) -> np.ndarray:
        uid, li = self.links[site]
        q, _ = self._movable_state(uid)
        zero = [0.0] * len(q)
        jt, _ = p.calculateJacobian(uid, li, [0.0, 0.0, 0.0], q, zero, zero, physicsClientId=self.client)
        return np.array(jt)[:, self._movable(uid)[1]]

    def mass_matrix(self) -> np.ndarray:
        """n x n joint-space inertia of the robot's joints (for experts)."""
        uid = self.robot_uid
        q, _ = self._movable_state(uid)
        cols = self._movable(uid)[1]
        return np.array(p.calculateMassMatrix(uid, q, physicsClientId=self.client))[np.ix_(cols, cols)]

    def bias_torques(self) -> np.ndarray:
        """Gravity and Coriolis/centrifugal torques on the robot's joints (for experts)."""
        uid = self.robot_uid
        q, qd = self._movable_state(uid)
        tau = np.array(p.calculateInverseDynamics(uid, q, qd, [0.0] * len(q), physicsClientId=self.client))
        return tau[self._movable(uid)[1]]

    def element_position(self, element: str) -> np.ndarray:
        return self._link(self.root_link[element])[0].copy()

    def element_orientation(self, element: str) -> np.ndarray:
        return np.array(xyzw_to_wxyz(self._link(self.root_link[element])[2]))

    # -- images
    def _matrices(self, camera: Camera) -> tuple[list[float], list[float]]:
        view = p.computeViewMatrix(list(camera.pos), list(camera.look_at), list(camera.up), physicsClientId=self.client)
        proj = p.computeProjectionMatrixFOV(camera.fovy, camera.width / camera.height, camera.near, camera.far,
                                            physicsClientId=self.client)
        # TinyRenderer's image lay half a pixel right of and above the camera's projection, where
        # MuJoCo's is centred on it (blocks' pixel centroids, docs/backends.md *images*). A shear of
        # half a pixel in x and y (column-major m[0][2], m[1][2]) moves it back.
        proj = list(proj)
        proj[8] += 1.0 / camera.width
        proj[9] += 1.0 / camera.height
        return view, proj

    def _light(self, camera: Camera) -> dict[str, object]:
        """TinyRenderer's light: the scene's first light if it declares one; else MuJoCo's
        headlight, which shines along the camera's axis, with TinyRenderer's specular term
        off. Its default light is a little off the axis: reach_colors' floor drew at 215
        grey levels against MuJoCo's 221, and the white arm one level above the floor
        (MuJoCo: four). Along the axis with its specular (5% of the albedo on every face
        that faces the camera, where MuJoCo's is a small highlight independent of the
        albedo) the floor drew at 229; without it at 217, every element within 5 levels
        of MuJoCo's (session 22, docs/backends.md)."""
        lights = self.scene.lights
        if not lights:
            axis = np.subtract(camera.pos, camera.look_at)
            return {"lightDirection": (axis / np.linalg.norm(axis)).tolist(), "lightSpecularCoeff": 0.0}
        d = np.asarray(lights[0].direction, dtype=float)
        return {"lightDirection": (-d / np.linalg.norm(d)).tolist(), "lightDiffuseCoeff": lights[0].diffuse}

    def render(self, camera: Camera) -> np.ndarray:
        view, proj = self._matrices(camera)
        _, _, rgba, _, _ = p.getCameraImage(camera.width, camera.height, view, proj, renderer=p.ER_TINY_RENDERER,
                                            flags=p.ER_NO_SEGMENTATION_MASK, shadow=0, physicsClientId=self.client,
                                            **self._light(camera))
        return np.asarray(rgba, dtype=np.uint8).reshape(camera.height, camera.width, 4)[:, :, :3].copy()

    def segmentation(self, camera: Camera) -> np.ndarray:
        view, proj = self._matrices(camera)
        _, _, _, _, seg = p.getCameraImage(camera.width, camera.height, view, proj, renderer=p.ER_TINY_RENDERER,
                                           flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX, shadow=0,
                                           physicsClientId=self.client)
        raw = np.asarray(seg, dtype=np.int64).reshape(camera.height, camera.width)
        out = np.zeros(raw.shape, dtype=np.int32)
        for v in np.unique(raw):
            if v < 0:
                continue
            uid, link = int(v) & ((1 << 24) - 1), (int(v) >> 24) - 1
            out[raw == v] = self.seg_lut.get((uid, link), 0)
        return out

    @staticmethod
    def batch(sims: Sequence[PybulletSim], outputs: dict[str, np.ndarray]) -> PybulletBatch:
        return PybulletBatch(sims, outputs)

    def close(self) -> None:
        if self.client >= 0:
            try:
                p.disconnect(physicsClientId=self.client)
            except Exception:  # p.error, or at interpreter exit a pybullet module already torn down
                pass
            self.client = -1

    def __del__(self) -> None:
        self.close()


class PybulletBatch:
    """Several PybulletSims stepped together, their robot state written into the
    caller's batch arrays (`outputs`: robot-state kind -> C-contiguous
    (worlds, ...) array; joint arrays as wide as the widest robot, padding left
    zero). Each world costs the fewest binding calls PyBullet allows (set
    torques, step, one joint-state read); damped worlds step one physics step
    of them all at a time, their damping torques solved together
    (`DampingBatch`), and a servo world steps through its own
    `PybulletSim._advance`, once per physics step; the values of all worlds become the
    batch arrays in one conversion per array, and planar arms get their
    fingertips from the core's planar kinematics for all worlds at once."""

    def __init__(self, sims: Sequence[PybulletSim], outputs: dict[str, np.ndarray]) -> None:
        self.sims = list(sims)
        k = len(sims)
        nj = [len(s.robot_joints) for s in sims]
        joints = joint_arrays(outputs, nj, "PybulletBatch")
        self.joints = joints
        width, self.q, self.qd = joints.width, joints.q, joints.qd
        self.tp = outputs.get("fingertip_position")
        self.tv = outputs.get("fingertip_velocity")
        chains = [planar_chain(s.scene.robot) for s in sims]
        want_tips = self.tp is not None or self.tv is not None
        planar = all(c is not None for c in chains)
        self.kinematics = PlanarBatch([c for c in chains if c is not None], width) if want_tips and planar else None
        if want_tips:
            tips = np.zeros((2, k, 3))  # one buffer, so the kinematics writes both with one call
            self.tp = self.tp if self.tp is not None else tips[0]
            self.tv = self.tv if self.tv is not None else tips[1]
            if self.kinematics is not None:
                self.kinematics.start(self.q, self.qd, self.tp, self.tv)
        self.link_tips = want_tips and not planar  # other robots: one link read per world
        self.n_ctrl = [s.n_ctrl for s in sims]
        self._ctrl: np.ndarray | None = None
        self._once: list[tuple[Any, ...]] = []
        self._servo: list[tuple[Any, ...]] = []
        self._damped: list[tuple[Any, ...]] = []
        self._joint_reads: list[tuple[Any, ...]] = []
        self._quiet = True  # every joint value finite and |(q, qd)| < 1e4 after the last step

    def step(self, ctrl: np.ndarray) -> None:
        """Step every world with its row of `ctrl` (its first `n_ctrl` entries),
        collecting the engine's raw state tuples; they become the batch arrays
        in one conversion per array."""
        if ctrl is not self._ctrl:
            self._bind(ctrl)
        setm, stepsim, states = p.setJointMotorControlArray, p.stepSimulation, p.getJointStates
        torque = p.TORQUE_CONTROL
        rows = ctrl.tolist()  # one conversion
        # positional arguments throughout (`PybulletSim._unused`)
        for j, c, uid, acts, z, nu in self._once:  # torques held over Bullet's own substeps
            setm(uid, acts, torque, z, z, rows[j] if nu is None else rows[j][:nu], z, z, c)
            stepsim(c)
        for j, s, nu in self._servo:  # servos: the force recomputed every physics step, by the world itself
            s._advance(rows[j] if nu is None else rows[j][:nu])
        for calls, damping, clients, undamped_robots in self._damped:  # one physics step of them all at a time
            damping.control(ctrl)
            robots = [(uid, acts, z, rows[j] if nu is None else rows[j][:nu], c) for j, c, uid, acts, z, nu in
                      undamped_robots]
            for _ in range(calls):
                damping.apply()
                for uid, acts, z, forces, c in robots:  # Bullet clears torques after every call
                    setm(uid, acts, torque, z, z, forces, z, z, c)
                for c in clients:
                    stepsim(c)
        per_joint: list[Any] = []  # (angle, velocity, reaction, torque) per joint, world after world
        gather = per_joint.extend
        for s, c, uid, joints in self._joint_reads:
            if s._reads:  # forget this step's reads, if any were made (a test is cheaper than the call)
                s._stale()  # and its live arrays stay stale until its own next step
            gather(states(uid, joints, c))
        values = list(map(_ANGLE, per_joint))
        values.extend(map(_VELOCITY, per_joint))
        self.joints.write(values)
        # the batch's fault check, on Python floats, made here so that the kinematics knows the values are finite
        self._quiet = math.hypot(*values) < 1e4
        if self.kinematics is not None:
            self.kinematics.write(finite=self._quiet)
        elif self.link_tips:
            assert self.tp is not None and self.tv is not None
            for j, s in enumerate(self.sims):
                assert s.fingertip is not None
                self.tp[j] = s.site_position(s.fingertip)
                self.tv[j] = s.site_velocity(s.fingertip)

    def _bind(self, ctrl: np.ndarray) -> None:
        """The plan of a step, fixed for the loop: per world its client, ids and
        control width (None: the row's full width, taken without a slice), by how
        it steps: once (torques held over Bullet's substeps), by its own servo
        loop, or, for damped worlds, one physics step of them all at a time with
        their damping torques from one `DampingBatch` (per number of calls)."""
        self._ctrl = ctrl
        width = ctrl.shape[1]
        once: list[tuple[Any, ...]] = []
        servo: list[tuple[Any, ...]] = []
        damped: dict[tuple[int, float], list[tuple[PybulletSim, tuple[Any, ...]]]] = {}
        for j, (s, nu) in enumerate(zip(self.sims, self.n_ctrl, strict=True)):
            entry = (j, s.client, s.robot_uid, s.act_joints, s._unused, None if nu == width else nu)
            if s.servo:
                servo.append((j, s, entry[-1]))
            elif s.damped:
                damped.setdefault((s.calls, s.scene.settings.timestep), []).append((s, entry))
            else:
                once.append(entry)
        self._once, self._servo = once, servo
        self._damped = []
        for (calls, h), members in damped.items():
            group = [s for s, _ in members]  # `in` by identity: a sim defines no equality
            batch = DampingBatch([(s.client, s.damped if s in group else []) for s in self.sims], h)
            undamped_robots = [entry for s, entry in members if not s._robot_damped and s.n_ctrl]
            self._damped.append((calls, batch, [s.client for s, _ in members], undamped_robots))
        self._joint_reads = [(s, s.client, s.robot_uid, s.robot_joints) for s in self.sims]

    def faults(self) -> dict[int, str]:
        """The check `step` made over every joint value; the worlds are looked at one by one only when it fails."""
        if self._quiet:
            return {}
        out = {}
        for j, s in enumerate(self.sims):
            s._refresh()
            f = s.faulted()
            if f is not None:
                out[j] = f
        return out
