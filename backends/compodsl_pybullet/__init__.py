"""PyBullet backend for compodsl: scenes as generated URDF, one `p.DIRECT` client per world.

Takes a backend-neutral `compodsl.scene.Scene` and returns a `PybulletSim`
(the `compodsl.backend.Sim` protocol) or URDF files (`compodsl_pybullet.urdf`).
Every place where Bullet's defaults differ from the core's conventions
(and MuJoCo's) is normalised explicitly, in one place each:

- quaternions: the core's wxyz <-> PyBullet's xyzw (`wxyz_to_xyzw`);
- angles: radians throughout (URDF and PyBullet both use radians);
- inertia: loaded from the file (`URDF_USE_INERTIA_FROM_FILE`);
- damping: Bullet's default linear/angular damping set to 0, joint damping
  set to the scene's value (`changeDynamics`);
- joint motors: Bullet's default velocity motors disabled (force 0), so a
  torque actuator is pure torque, as in MuJoCo;
- time: `fixedTimeStep = timestep * substeps` with `numSubSteps = substeps`,
  so one `stepSimulation` is one control step of `substeps` physics steps of
  the scene's timestep, with the torque held over all of them;
- position servos: PyBullet's POSITION_CONTROL is a constraint, not MuJoCo's
  PD force; the servo force `kp (target - q) - kv qd`, clipped to the force
  range, is computed here and applied as a torque every physics step;
- rendering: `ER_TINY_RENDERER` (software, headless) with segmentation.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from compodsl.backend import Capabilities, scene_elements
from compodsl.envs import OBSERVATIONS
from compodsl.errors import BackendError, Diagnostic
from compodsl.scene import Camera, InitialState, PlanarChain, Scene, SceneElement, wxyz_to_xyzw
from compodsl_pybullet.quiet import import_pybullet
from compodsl_pybullet.urdf import UrdfLinks, element_urdf

p = import_pybullet()  # `import pybullet`, without its banner in the CLI's output

__all__ = ["PybulletBackend", "PybulletSim"]

# (group, mask) per collision class; a pair collides if (g1 & m2) and (g2 & m1).
COLLISION_BITS = {"none": (0, 0), "ground": (1, 4), "robot": (2, 4), "object": (4, 7)}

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
        """One URDF per element, plus `<world>__scene.json` saying where each goes
        (base pose with xyzw quaternion, fixed base, the URDF load flags) and the
        physics settings, so the world can be rebuilt with PyBullet alone."""
        out.mkdir(parents=True, exist_ok=True)
        stem = scene.world.replace("/", "_")
        files, bodies = [], []
        state = scene.default_state()
        for name, u in self.urdfs(scene).items():
            el = scene.element(name)
            assert el.body is not None
            path = out / f"{stem}__{name}.urdf"
            path.write_text(u.text)
            files.append(path)
            quat = el.body.quat if el.body.joint is None or el.body.joint.type == "free" else (1.0, 0.0, 0.0, 0.0)
            bodies.append({"element": name, "urdf": path.name, "basePosition": list(state.positions.get(name, el.body.pos)),
                           "baseOrientation": list(wxyz_to_xyzw(quat)), "useFixedBase": u.fixed_base,
                           "flags": "URDF_USE_INERTIA_FROM_FILE"})
        s = scene.settings
        manifest = {"world": scene.world, "gravity": [0.0, 0.0, s.gravity], "fixedTimeStep": s.timestep * s.substeps,
                    "numSubSteps": s.substeps, "bodies": bodies}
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
        if self.servo:  # the servo force is recomputed every physics step
            p.setPhysicsEngineParameter(fixedTimeStep=s.timestep, numSubSteps=0, physicsClientId=c)
        else:
            p.setPhysicsEngineParameter(fixedTimeStep=s.timestep * self.substeps, numSubSteps=self.substeps,
                                        physicsClientId=c)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=c)
        self.uids: dict[str, int] = {}
        self.links: dict[str, tuple[int, int]] = {}  # body/site name -> (uid, link)
        self.joints: dict[str, tuple[int, int]] = {}
        self.fixed: dict[str, bool] = {}
        seg: dict[tuple[int, int], int] = {}
        index = {e.name: i for i, e in enumerate(scene.elements)}
        for name, u in urdfs.items():
            el = scene.element(name)
            path = tmp / f"{abs(hash(u.text))}.urdf"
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
            self._normalise(uid, el)
        self.seg_lut = seg
        robot = scene.robot
        self.robot_uid = self.uids[robot.name] if robot is not None and robot.name in self.uids else -1
        self.robot_joints = [self.joints[j.name][1] for j in (robot.joints if robot is not None else [])]
        acts = scene.actuators
        self.n_ctrl = len(acts)
        self.act_joints = [self.joints[a.joint][1] for a in acts]
        self.act_low = np.array([a.ctrl_range[0] for a in acts])
        self.act_high = np.array([a.ctrl_range[1] for a in acts])
        self.force_low = np.array([a.force_range[0] for a in acts])
        self.force_high = np.array([a.force_range[1] for a in acts])
        self.kp = np.array([a.kp for a in acts])
        self.kv = np.array([a.kv for a in acts])
        self.tip_cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.joint_cache: tuple[np.ndarray, np.ndarray] | None = None
        self.root_link = {el.name: el.body.name for el in scene.elements if el.body is not None}
        self.static_pos: dict[str, tuple[float, float, float]] = {}
        self._fault: str | None = None

    def _normalise(self, uid: int, el: SceneElement) -> None:
        """Bullet's defaults off: damping, velocity motors; friction and collision classes from the scene."""
        c = self.client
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
            p.changeDynamics(uid, li, linearDamping=0.0, angularDamping=0.0,
                             lateralFriction=gs[0].friction if gs else 1.0, physicsClientId=c)
            cls = max((g.collision for g in gs), key=lambda k: COLLISION_BITS[k][0], default="none")
            group, mask = COLLISION_BITS[cls]
            p.setCollisionFilterGroupMask(uid, li, group, mask, physicsClientId=c)
        for j in range(p.getNumJoints(uid, physicsClientId=c)):
            info = p.getJointInfo(uid, j, physicsClientId=c)
            if info[2] != p.JOINT_FIXED:
                p.setJointMotorControl2(uid, j, p.VELOCITY_CONTROL, force=0.0, physicsClientId=c)
                p.changeDynamics(uid, j, jointDamping=float(info[6]), physicsClientId=c)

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
        self.tip_cache.clear()
        self.joint_cache = None
        self._fault = None

    def step(self, ctrl: np.ndarray) -> None:
        c, uid = self.client, self.robot_uid
        if self.servo:
            for _ in range(self.substeps):
                q, qd = self._joint_state(self.act_joints)
                target = np.clip(ctrl, self.act_low, self.act_high)
                tau = np.clip(self.kp * (target - q) - self.kv * qd, self.force_low, self.force_high)
                p.setJointMotorControlArray(uid, self.act_joints, p.TORQUE_CONTROL, forces=tau.tolist(),
                                            physicsClientId=c)
                p.stepSimulation(physicsClientId=c)
        else:
            if self.n_ctrl:
                p.setJointMotorControlArray(uid, self.act_joints, p.TORQUE_CONTROL, forces=ctrl.tolist(),
                                            physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
        self.tip_cache.clear()
        self.joint_cache = None

    def faulted(self) -> str | None:
        if self.robot_uid < 0:
            return None
        q, qd = self._robot_state()
        if float(qd @ qd) < 1e8 and math.isfinite(float(q @ q)):
            return None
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
        hit = self.joint_cache
        if hit is None:
            states = p.getJointStates(self.robot_uid, self.robot_joints, physicsClientId=self.client)
            qq = np.array([st[:2] for st in states]).T
            hit = self.joint_cache = (qq[0], qq[1])
        return hit

    def qpos(self) -> np.ndarray:
        return self._robot_state()[0].copy()

    def qvel(self) -> np.ndarray:
        return self._robot_state()[1].copy()

    def set_joint_positions(self, q: Sequence[float]) -> None:
        for j, v in zip(self.robot_joints, q, strict=True):
            p.resetJointState(self.robot_uid, j, float(v), 0.0, physicsClientId=self.client)
        self.tip_cache.clear()
        self.joint_cache = None

    def _link(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        hit = self.tip_cache.get(name)
        if hit is None:
            uid, li = self.links[name]
            if li < 0:
                pos, _ = p.getBasePositionAndOrientation(uid, physicsClientId=self.client)
                vel, _ = p.getBaseVelocity(uid, physicsClientId=self.client)
                hit = (np.array(pos), np.array(vel))
            else:
                s = p.getLinkState(uid, li, computeLinkVelocity=1, computeForwardKinematics=1,
                                   physicsClientId=self.client)
                hit = (np.array(s[4]), np.array(s[6]))
            self.tip_cache[name] = hit
        return hit

    def site_position(self, site: str) -> np.ndarray:
        return self._link(site)[0].copy()

    def site_velocity(self, site: str) -> np.ndarray:
        return self._link(site)[1].copy()

    def site_jacobian(self, site: str) -> np.ndarray:
        uid, li = self.links[site]
        movable = [j for j in range(p.getNumJoints(uid, physicsClientId=self.client))
                   if p.getJointInfo(uid, j, physicsClientId=self.client)[2] != p.JOINT_FIXED]
        states = p.getJointStates(uid, movable, physicsClientId=self.client)
        q = [s[0] for s in states]
        zero = [0.0] * len(q)
        jt, _ = p.calculateJacobian(uid, li, [0.0, 0.0, 0.0], q, zero, zero, physicsClientId=self.client)
        jac = np.array(jt)
        cols = [movable.index(j) for j in self.robot_joints]
        return jac[:, cols]

    def _movable_state(self) -> tuple[list[int], list[float], list[float]]:
        uid, c = self.robot_uid, self.client
        movable = [j for j in range(p.getNumJoints(uid, physicsClientId=c))
                   if p.getJointInfo(uid, j, physicsClientId=c)[2] != p.JOINT_FIXED]
        states = p.getJointStates(uid, movable, physicsClientId=c)
        return movable, [s[0] for s in states], [s[1] for s in states]

    def mass_matrix(self) -> np.ndarray:
        """n x n joint-space inertia of the robot's joints (for experts)."""
        movable, q, _ = self._movable_state()
        m = np.array(p.calculateMassMatrix(self.robot_uid, q, physicsClientId=self.client))
        cols = [movable.index(j) for j in self.robot_joints]
        return m[np.ix_(cols, cols)]

    def bias_torques(self) -> np.ndarray:
        """Gravity and Coriolis/centrifugal torques on the robot's joints (for experts)."""
        movable, q, qd = self._movable_state()
        tau = np.array(p.calculateInverseDynamics(self.robot_uid, q, qd, [0.0] * len(q), physicsClientId=self.client))
        return tau[[movable.index(j) for j in self.robot_joints]]

    def element_position(self, element: str) -> np.ndarray:
        return self._link(self.root_link[element])[0].copy()

    # -- images
    def _matrices(self, camera: Camera) -> tuple[list[float], list[float]]:
        view = p.computeViewMatrix(list(camera.pos), list(camera.look_at), list(camera.up), physicsClientId=self.client)
        proj = p.computeProjectionMatrixFOV(camera.fovy, camera.width / camera.height, camera.near, camera.far,
                                            physicsClientId=self.client)
        return view, proj

    def _light(self) -> dict[str, object]:
        lights = self.scene.lights
        if not lights:
            return {}
        d = np.asarray(lights[0].direction, dtype=float)
        return {"lightDirection": (-d / np.linalg.norm(d)).tolist(), "lightDiffuseCoeff": lights[0].diffuse}

    def render(self, camera: Camera) -> np.ndarray:
        view, proj = self._matrices(camera)
        _, _, rgba, _, _ = p.getCameraImage(camera.width, camera.height, view, proj, renderer=p.ER_TINY_RENDERER,
                                            flags=p.ER_NO_SEGMENTATION_MASK, shadow=0, physicsClientId=self.client,
                                            **self._light())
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
            except p.error:
                pass
            self.client = -1

    def __del__(self) -> None:
        self.close()


class PybulletBatch:
    """Several PybulletSims with the same robot layout stepped together. Each world
    costs the fewest binding calls PyBullet allows (set torques, step, one joint
    state read, one fingertip link read); the robot state lands in batch arrays
    that every requested field is copied from in one operation."""

    def __init__(self, sims: Sequence[PybulletSim], outputs: dict[str, np.ndarray]) -> None:
        self.sims = list(sims)
        self.outputs = outputs  # robot-state kind -> the caller's (worlds, ...) array, written in place
        k, nj = len(sims), len(sims[0].robot_joints)
        self.q, self.qd = np.zeros((k, nj)), np.zeros((k, nj))
        from compodsl.scene import planar_chain

        chains = [planar_chain(s.scene.robot) for s in sims]
        # planar arms: the fingertip from the core's planar kinematics, saving a link read per world
        self.chains = [c for c in chains if c is not None] if all(c is not None for c in chains) else None
        self.plan = []
        for s in sims:
            tip = s.scene.robot.fingertip if s.scene.robot is not None else None
            uid, link = s.links[tip] if tip is not None and self.chains is None else (-1, -1)
            self.plan.append((s.client, s.robot_uid, s.act_joints, s.robot_joints, uid, link, s.servo))

    def step(self, ctrl: np.ndarray) -> None:
        """Step every world, collecting the engine's raw state tuples; they become
        the batch arrays in one conversion per field for all worlds."""
        setm, stepsim, states, link_state = (p.setJointMotorControlArray, p.stepSimulation, p.getJointStates,
                                             p.getLinkState)
        torque = p.TORQUE_CONTROL
        joint_rows, tips = [], []
        for j, (c, uid, acts, joints, tuid, tlink, servo) in enumerate(self.plan):
            s = self.sims[j]
            if servo:
                s.step(ctrl[j])
            else:
                setm(uid, acts, torque, forces=ctrl[j].tolist(), physicsClientId=c)
                stepsim(physicsClientId=c)
            s.tip_cache.clear()
            s.joint_cache = None
            joint_rows.append(states(uid, joints, physicsClientId=c))
            if tlink >= 0:
                ls = link_state(tuid, tlink, computeLinkVelocity=1, computeForwardKinematics=1, physicsClientId=c)
                tips.append(ls[4] + ls[6])
        qq = np.array([[x[:2] for x in row] for row in joint_rows])  # (worlds, joints, 2)
        self.q, self.qd = qq[:, :, 0], qq[:, :, 1]
        out = self.outputs
        if "joint_positions" in out:
            out["joint_positions"][:] = self.q
        if "joint_velocities" in out:
            out["joint_velocities"][:] = self.qd
        if tips:
            t = np.array(tips)
            if "fingertip_position" in out:
                out["fingertip_position"][:] = t[:, :3]
            if "fingertip_velocity" in out:
                out["fingertip_velocity"][:] = t[:, 3:]
        elif self.chains is not None and ("fingertip_position" in out or "fingertip_velocity" in out):
            pos, vel = planar_tips(self.chains, self.q, self.qd)
            if "fingertip_position" in out:
                out["fingertip_position"][:] = pos
            if "fingertip_velocity" in out:
                out["fingertip_velocity"][:] = vel

    def faults(self) -> dict[int, str]:
        if float(np.einsum("ij,ij->", self.qd, self.qd)) < 1e8 and math.isfinite(float(self.q.sum())):
            return {}
        out = {}
        for j, s in enumerate(self.sims):
            s.joint_cache = None
            f = s.faulted()
            if f is not None:
                out[j] = f
        return out


def planar_tips(chains: Sequence[PlanarChain], q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fingertip positions and velocities of worlds whose robots are planar chains of one length."""
    base = np.array([c.base for c in chains])
    off = np.array([c.offsets for c in chains])
    z = np.exp(1j * np.cumsum(q, axis=1)) * (off[:, :, 0] + 1j * off[:, :, 1])
    tip, vel = z.sum(1), (1j * np.cumsum(qd, axis=1) * z).sum(1)
    pos = np.stack([tip.real, tip.imag, off[:, :, 2].sum(1)], axis=1) + base
    return pos, np.stack([vel.real, vel.imag, np.zeros(len(q))], axis=1)
