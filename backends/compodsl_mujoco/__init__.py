"""MuJoCo backend for compodsl: scenes built with `mujoco.MjSpec` (no XML splicing).

Takes a backend-neutral `compodsl.scene.Scene` and returns a `MujocoSim`
(the `compodsl.backend.Sim` protocol) or MJCF files. The scene's primitives
map one to one onto MjSpec elements; names stay hierarchical
(`arm3/red/red_block`), and `MujocoBackend.compile` maps a MuJoCo compile
error that names an element back to the spec line that declared it.

Rendering uses fast visual settings (no shadow map, no multisampling, a small
offscreen buffer): MuJoCo's defaults render ~25 frames/s here, these ~2,000.
"""

from __future__ import annotations

import atexit
import hashlib
import math
import os
import re
import sys
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from compodsl.backend import Capabilities, joint_arrays, scene_elements
from compodsl.envs import OBSERVATIONS
from compodsl.errors import BackendError, Diagnostic
from compodsl.scene import Body, Camera, Geom, InitialState, Scene, SceneElement


def _headless_default() -> None:
    """MuJoCo picks its OpenGL platform when it is imported. Without a display (a
    server, CI) its default, GLFW, has no context to render into and the first render
    fails; EGL renders offscreen (Mesa's software EGL is enough), so it is the default
    there. A MUJOCO_GL the user set is kept."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        os.environ.setdefault("MUJOCO_GL", "egl")


_headless_default()

import mujoco  # noqa: E402 - after the platform is chosen

__all__ = ["MujocoBackend", "MujocoSim"]

# (contype, conaffinity) per collision class; see compodsl.scene.Collision.
CONTACT_BITS = {"none": (0, 0), "ground": (1, 1), "robot": (2, 0), "object": (1, 3), "slider": (2, 2)}
SHAPES = {"box": mujoco.mjtGeom.mjGEOM_BOX, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
          "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER}
# Smallest offscreen buffer: enough for the cameras and for `render()` figures.
MIN_OFFSCREEN = (640, 480)
# pybullet TinyRenderer's default Phong coefficients (its shader's constructor), which the
# MuJoCo headlight copies so that both backends draw a colour at the same grey level.
TINY_AMBIENT, TINY_DIFFUSE, TINY_SPECULAR = 0.6, 0.35, 0.05

# Kinds this backend refuses, with why; everything the core lowers is supported.
REFUSED: dict[str, str] = {
    "kuka_iiwa": "the KUKA model ships as pybullet_data SDF/URDF with Bullet-specific tags, which MuJoCo cannot load",
    "mesh_object": "mesh assets from pybullet_data are not lowered to scene primitives yet",
    "urdf_object": "objects defined as pybullet_data URDF files are not translated to MJCF",
    "object_set": "sets of pybullet_data URDF objects are not translated to MJCF",
}


class MujocoBackend:
    name = "mujoco"

    def __init__(self) -> None:
        self.capabilities = Capabilities(
            elements=scene_elements(REFUSED), observations=frozenset(OBSERVATIONS),
            features=frozenset({"image", "segmentation", "torque_control", "position_control", "jacobian"}),
        )

    def spec(self, scene: Scene) -> mujoco.MjSpec:
        return build_spec(scene)

    def compile(self, scene: Scene, spec: mujoco.MjSpec | None = None) -> mujoco.MjModel:
        """Compile, turning a MuJoCo error that names an element into a diagnostic at its spec span."""
        spec = spec or build_spec(scene)
        try:
            return spec.compile()
        except Exception as e:  # noqa: BLE001 - MuJoCo raises plain ValueError / mujoco.FatalError
            raise BackendError(compile_diagnostic(scene, str(e))) from None

    def build(self, scene: Scene) -> MujocoSim:
        spec = build_spec(scene)
        model = self.compile(scene, spec)
        return MujocoSim(scene, model, content=hashlib.sha1(spec.to_xml().encode()).hexdigest())

    def export(self, scene: Scene, out: Path) -> list[Path]:
        out.mkdir(parents=True, exist_ok=True)
        spec = build_spec(scene, scene.default_state())
        self.compile(scene, spec)
        path = out / (scene.world.replace("/", "_") + ".xml")
        path.write_text(spec.to_xml())
        return [path]


def compile_diagnostic(scene: Scene, message: str) -> Diagnostic:
    names = re.findall(r"[Nn]ame '([^']+)'", message)
    span = next((s for n in names if (s := scene.span_of(n)) is not None), None)
    first = message.strip().splitlines()[0] if message.strip() else "compile error"
    return Diagnostic("E430", f"MuJoCo cannot compile world `{scene.world}`: {first}", span,
                      "the element at this line produced a model MuJoCo refuses; check its parameters")


# ---- MjSpec construction ---------------------------------------------------------------
def build_spec(scene: Scene, state: InitialState | None = None) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = scene.world.replace("/", "_")
    spec.compiler.degree = False  # the core's angles are radians
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.option.timestep = scene.settings.timestep
    spec.option.gravity = [0.0, 0.0, scene.settings.gravity]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    # A NaN state must reach the env's fault check (and truncate the episode), not be
    # silently replaced by MuJoCo's automatic reset to the initial pose.
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    w = max([c.width for c in scene.cameras] + [MIN_OFFSCREEN[0]])
    h = max([c.height for c in scene.cameras] + [MIN_OFFSCREEN[1]])
    spec.visual.global_.offwidth = w
    spec.visual.global_.offheight = h
    _light_like_tiny_renderer(spec, scene)
    spec.stat.extent = 2.0
    spec.stat.center = [0.0, 0.0, 0.0]
    positions = state.positions if state is not None else {}
    # Tools mounted on another element's body (a peg on the fingertip) go in last.
    for el in sorted(scene.elements, key=lambda e: e.parent is not None):
        if el.body is not None:
            parent = spec.body(el.parent) if el.parent is not None else spec.worldbody
            _add_body(parent, el.body, el, positions.get(el.name) if el.parent is None else None)
        if el.camera is not None:
            c = el.camera
            cam = spec.worldbody.add_camera(name=c.name, pos=list(c.pos), quat=list(c.quat), fovy=c.fovy)
            cam.resolution = [c.width, c.height]
        if el.light is not None:
            lt = el.light
            spec.worldbody.add_light(name=lt.name, pos=list(lt.pos), dir=list(lt.direction),
                                     diffuse=[lt.diffuse] * 3, type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                                     castshadow=False)
    for a in scene.actuators:
        act = spec.add_actuator(name=a.name, target=a.joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        if a.mode == "torque":
            act.set_to_motor()
        else:
            act.set_to_position(kp=a.kp, kv=a.kv)
        act.ctrlrange = list(a.ctrl_range)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = list(a.force_range)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    for el in scene.elements:
        if el.fingertip is not None:
            spec.add_sensor(name=f"{el.fingertip}/linvel", type=mujoco.mjtSensor.mjSENS_FRAMELINVEL,
                            objtype=mujoco.mjtObj.mjOBJ_SITE, objname=el.fingertip)
    return spec


def _light_like_tiny_renderer(spec: mujoco.MjSpec, scene: Scene) -> None:
    """Light the scene the way pybullet's `ER_TINY_RENDERER` does, so one spec's images
    look alike in both backends: Phong with ambient 0.6, diffuse 0.35 and specular 0.05.
    MuJoCo's default headlight (ambient 0.1, diffuse 0.4, specular 0.5) drew reach_colors'
    floor at 140 grey levels, a white arm at 108 and the black block at 30, against
    pybullet's 215, 197 and 0 (docs/backends.md). The headlight looks along the camera;
    a declared light takes the diffuse part, as pybullet's `lightDirection` /
    `lightDiffuseCoeff` do."""
    hl = spec.visual.headlight
    hl.ambient = [TINY_AMBIENT] * 3
    hl.diffuse = [0.0 if scene.lights else TINY_DIFFUSE] * 3
    hl.specular = [TINY_SPECULAR] * 3


def _add_body(parent: Any, body: Body, el: SceneElement, pos: Any) -> Any:
    b = parent.add_body(name=body.name, pos=list(pos if pos is not None else body.pos), quat=list(body.quat))
    if body.inertial is not None:
        b.mass = body.inertial.mass
        b.inertia = list(body.inertial.diag)
        b.ipos = list(body.inertial.com)
        b.explicitinertial = True
    j = body.joint
    if j is not None:
        if j.type == "free":
            b.add_freejoint(name=j.name)
        elif j.type == "planar":  # two slides on the same body, as in the GPS models
            for suffix, axis in (("x", [1.0, 0.0, 0.0]), ("y", [0.0, 1.0, 0.0])):
                b.add_joint(name=f"{j.name}/{suffix}", axis=axis, damping=j.damping, type=mujoco.mjtJoint.mjJNT_SLIDE,
                            limited=mujoco.mjtLimited.mjLIMITED_FALSE)
        else:
            jt = b.add_joint(name=j.name, axis=list(j.axis), damping=j.damping,
                             type=mujoco.mjtJoint.mjJNT_HINGE if j.type == "hinge" else mujoco.mjtJoint.mjJNT_SLIDE)
            if j.range is not None:
                jt.range = list(j.range)
                jt.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            else:
                jt.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    for g in body.geoms:
        _add_geom(b, g)
    for s in body.sites:
        b.add_site(name=s.name, pos=list(s.pos), size=[0.01, 0.01, 0.01], rgba=[0, 0, 0, 0])
    for c in body.children:
        _add_body(b, c, el, None)
    return b


def _add_geom(b: Any, g: Geom) -> None:
    size = list(g.size) + [0.0] * (3 - len(g.size))
    contype, conaffinity = CONTACT_BITS[g.collision]
    b.add_geom(name=g.name, type=SHAPES[g.shape], size=size, pos=list(g.pos), quat=list(g.quat),
               rgba=list(g.rgba), contype=contype, conaffinity=conaffinity,
               friction=[g.friction, 0.005, 0.0001], mass=0.0)


# ---- running a world -----------------------------------------------------------------------
class MujocoSim:
    """One world in MuJoCo. State queries read MjData directly; after every
    `step` the positions and velocities stage is current (see `step`)."""

    def __init__(self, scene: Scene, model: mujoco.MjModel, content: str) -> None:
        self.scene = scene
        self.model = m = model
        self.content = content  # the MjSpec's digest: sims with the same one share renderers
        self.data = mujoco.MjData(m)
        self.n_ctrl = m.nu
        self.substeps = scene.settings.substeps
        robot = scene.robot
        joints = robot.joints if robot is not None else []
        self.joint_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j.name) for j in joints]
        self.qpos_adr = np.array([m.jnt_qposadr[i] for i in self.joint_ids], dtype=np.intp)
        self.dof_adr = np.array([m.jnt_dofadr[i] for i in self.joint_ids], dtype=np.intp)
        self.ctrl_low = m.actuator_ctrlrange[:, 0].copy()
        self.ctrl_high = m.actuator_ctrlrange[:, 1].copy()
        self.site_ids = {m.site(i).name: i for i in range(m.nsite)}
        self.site_vel_adr = {m.sensor(i).name.removesuffix("/linvel"): int(m.sensor_adr[i]) for i in range(m.nsensor)}
        self.body_ids = {el.name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, el.body.name)
                         for el in scene.elements if el.body is not None}
        self.free_adr = {el.name: int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, el.body.joint.name)])
                         for el in scene.elements if el.free and el.body is not None and el.body.joint is not None}
        self.body_pos0 = m.body_pos.copy()
        # segmentation: geom id -> 1 + element index
        self.seg_lut = np.zeros(m.ngeom + 1, dtype=np.int32)
        for idx, el in enumerate(scene.elements):
            if el.body is None:
                continue
            for b in el.body.walk():
                for g in b.geoms:
                    self.seg_lut[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g.name)] = idx + 1
        # True when the position/velocity stage (kinematics, sensors) matches the
        # state. A MujocoBatch steps with plain mj_step and leaves it stale; the
        # first query then runs mj_step1.
        self._fresh = True
        # MjData's arrays are fixed views: take them once (each attribute access costs a binding call)
        self._qpos_view, self._qvel_view, self._ctrl_view = self.data.qpos, self.data.qvel, self.data.ctrl
        self._site_xpos, self._sensordata = self.data.site_xpos, self.data.sensordata
        self._xpos, self._qfrc_bias = self.data.xpos, self.data.qfrc_bias
        self._qpos_sl, self._qvel_sl = _as_slice(self.qpos_adr), _as_slice(self.dof_adr)
        self._jacp, self._full_m = np.zeros((3, m.nv)), np.zeros((m.nv, m.nv))  # experts' query buffers
        mujoco.mj_forward(m, self.data)

    def _sync(self) -> None:
        mujoco.mj_step1(self.model, self.data)
        self._fresh = True

    def live(self, kind: str, name: str | None = None) -> np.ndarray | None:
        """Views of MjData's own arrays that hold the value after every `step`
        and `reset` (`compodsl.backend.LiveState`); read them, never write them.
        A batch step (`MujocoBatch`) leaves them stale until this sim's next step."""
        if kind == "joint_positions" and isinstance(self._qpos_sl, slice):
            return self._qpos_view[self._qpos_sl]
        if kind == "joint_velocities" and isinstance(self._qvel_sl, slice):
            return self._qvel_view[self._qvel_sl]
        if kind == "site_position" and name in self.site_ids:
            return self._site_xpos[self.site_ids[name]]
        if kind == "site_velocity" and name in self.site_vel_adr:
            a = self.site_vel_adr[name]
            return self._sensordata[a:a + 3]
        if kind == "element_position" and name in self.body_ids:
            return self._xpos[self.body_ids[name]]
        return None

    # -- control
    def reset(self, state: InitialState) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        m.body_pos[:] = self.body_pos0
        for name, pos in state.positions.items():
            if name in self.free_adr:
                a = self.free_adr[name]
                d.qpos[a:a + 3] = pos
            elif name in self.body_ids:
                m.body_pos[self.body_ids[name]] = pos
        for jname, q in state.qpos.items():
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, jname)
            d.qpos[m.jnt_qposadr[jid]] = q
        mujoco.mj_forward(m, d)
        self._fresh = True

    def step(self, ctrl: Sequence[float] | np.ndarray) -> None:
        """`substeps` physics steps with `ctrl`, split so that no stage is computed
        twice: the previous call's trailing `mj_step1` already did this step's
        position/velocity stage, so `mj_step2` finishes it, `mj_step` does the
        rest, and a final `mj_step1` leaves kinematics and sensors current for
        the observation (`mj_step1` + `mj_step2` is exactly `mj_step`)."""
        m, d = self.model, self.data
        self._ctrl_view[:] = ctrl  # MuJoCo clamps to ctrlrange itself (ctrllimited)
        if self._fresh:
            mujoco.mj_step2(m, d)
            if self.substeps > 1:
                mujoco.mj_step(m, d, self.substeps - 1)
        else:
            mujoco.mj_step(m, d, self.substeps)
        mujoco.mj_step1(m, d)
        self._fresh = True

    def faulted(self) -> str | None:
        """NaN or Inf anywhere in the dynamics ends up in the velocities (MuJoCo's
        automatic reset is off), and so does divergence: one norm, on Python
        floats (right after physics `float(qvel @ qvel)` took the single env
        from 0.72 to 0.65 of the raw step's rate, this from 0.72 to 0.72:
        docs/backends.md, session 8)."""
        qvel = self._qvel_view
        if math.hypot(*qvel.tolist()) < 1e4:  # NaN compares False
            return None
        if not (np.isfinite(self._qpos_view).all() and np.isfinite(qvel).all()):
            return "the state has NaN or Inf"
        return "joint velocities above 1e4: the simulation diverged"

    # -- state
    def qpos(self) -> np.ndarray:
        if not self._fresh:
            self._sync()
        return self._qpos_view[self._qpos_sl]

    def qvel(self) -> np.ndarray:
        if not self._fresh:
            self._sync()
        return self._qvel_view[self._qvel_sl]

    def set_joint_positions(self, q: Sequence[float]) -> None:
        self.data.qpos[self.qpos_adr] = q
        self.data.qvel[:] = 0
        mujoco.mj_forward(self.model, self.data)
        self._fresh = True

    def site_position(self, site: str) -> np.ndarray:
        if not self._fresh:
            self._sync()
        return self._site_xpos[self.site_ids[site]].copy()

    def site_velocity(self, site: str) -> np.ndarray:
        if not self._fresh:
            self._sync()
        a = self.site_vel_adr[site]
        return self._sensordata[a:a + 3].copy()

    def site_jacobian(self, site: str) -> np.ndarray:
        if not self._fresh:
            self._sync()
        jacp = self._jacp
        mujoco.mj_jacSite(self.model, self.data, jacp, None, self.site_ids[site])
        return jacp[:, self._qvel_sl].copy()

    def mass_matrix(self) -> np.ndarray:
        """n x n joint-space inertia of the robot's joints (for experts)."""
        if not self._fresh:  # after a batch step
            self._sync()
        full = self._full_m
        mujoco.mj_fullM(self.model, self.data, full)
        dofs = self._qvel_sl
        return full[dofs, dofs].copy() if isinstance(dofs, slice) else full[np.ix_(dofs, dofs)]

    def bias_torques(self) -> np.ndarray:
        """Gravity and Coriolis/centrifugal torques on the robot's joints (for experts)."""
        if not self._fresh:
            self._sync()
        return self._qfrc_bias[self._qvel_sl].copy()

    def element_position(self, element: str) -> np.ndarray:
        if not self._fresh:
            self._sync()
        return self._xpos[self.body_ids[element]].copy()

    def element_orientation(self, element: str) -> np.ndarray:
        if not self._fresh:
            self._sync()
        return self.data.xquat[self.body_ids[element]].copy()

    # -- images
    def _renderer(self, camera: Camera, segmentation: bool) -> mujoco.Renderer:
        return _shared_renderer(self.content, self.model, camera, segmentation)

    def _camera(self, camera: Camera) -> Any:
        # A figure view of a declared camera ("cam#figure") renders through that camera.
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera.name.partition("#")[0])
        if cid >= 0:
            return cid
        cam = mujoco.MjvCamera()  # a camera not in the model (e.g. a figure view)
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        off = np.subtract(camera.pos, camera.look_at)
        dist = float(np.linalg.norm(off))
        cam.lookat[:] = camera.look_at
        cam.distance = dist
        cam.azimuth = float(np.degrees(np.arctan2(off[1], off[0]))) + 180
        cam.elevation = -float(np.degrees(np.arcsin(off[2] / dist)))
        return cam

    def render(self, camera: Camera) -> np.ndarray:
        if not self._fresh:
            self._sync()
        r = self._renderer(camera, False)
        r.update_scene(self.data, camera=self._camera(camera))
        return r.render()

    def segmentation(self, camera: Camera) -> np.ndarray:
        if not self._fresh:
            self._sync()
        r = self._renderer(camera, True)
        r.update_scene(self.data, camera=self._camera(camera))
        seg = r.render()
        ids = seg[:, :, 0]
        geom = (seg[:, :, 1] == mujoco.mjtObj.mjOBJ_GEOM) & (ids >= 0)
        return np.where(geom, self.seg_lut[np.clip(ids, 0, len(self.seg_lut) - 1)], 0).astype(np.int32)

    @staticmethod
    def batch(sims: Sequence[MujocoSim], outputs: dict[str, np.ndarray]) -> MujocoBatch:
        return MujocoBatch(sims, outputs)

    def close(self) -> None:
        """Nothing of the sim's own to release: its renderers are the process's, shared with
        the other sims of its MjSpec (`_RENDERERS`)."""


#: This process's renderers by (MjSpec digest, width, height, segmentation). The lockstep
#: envs of a world, and its envs built again after the runtime's env cache closed them,
#: have models compiled from one MjSpec; they differ only in the `body_pos` that `reset`
#: writes, and a renderer draws every position from the MjData it is given, so one
#: renderer draws them all (tests/backends/test_mujoco_renderers.py). A renderer, a GL
#: context with its buffers, took about 25 ms to make: 9% of a reach_colors collection
#: round, whose 11 worlds x 12 lockstep envs made 132 of them per worker.
_RENDERERS: OrderedDict[tuple[str, int, int, bool], mujoco.Renderer] = OrderedDict()
MAX_RENDERERS = 16  # the least recently used is closed past this


def _shared_renderer(content: str, model: mujoco.MjModel, camera: Camera, segmentation: bool) -> mujoco.Renderer:
    key = (content, camera.width, camera.height, segmentation)
    r = _RENDERERS.get(key)
    if r is not None:
        _RENDERERS.move_to_end(key)
        return r
    while len(_RENDERERS) >= MAX_RENDERERS:
        _RENDERERS.popitem(last=False)[1].close()
    r = _RENDERERS[key] = mujoco.Renderer(model, camera.height, camera.width)
    if segmentation:
        r.enable_segmentation_rendering()
    return r


@atexit.register
def _close_renderers() -> None:
    """Close the shared renderers while MuJoCo's module is alive (atexit runs this before
    the runtime's `close_envs`, registered earlier)."""
    for r in _RENDERERS.values():
        r.close()
    _RENDERERS.clear()


class MujocoBatch:
    """Several MujocoSims stepped together, their robot state written into the
    caller's batch arrays.

    `outputs` maps robot-state kinds (`compodsl.envs.BATCH_KINDS`) to
    C-contiguous (worlds, ...) arrays that the batch writes in place; robots
    may have different joint counts, the joint arrays are then as wide as the
    widest and the padding stays zero. Robots that are planar chains
    (`compodsl.scene.PlanarChain`) are stepped with the very call a raw loop
    makes, `mj_step(m, d, substeps)`, after one copy of the control row; their
    joint states are gathered after the loop in one call per array, and
    fingertip positions and velocities come from planar kinematics for all
    worlds at once (equal to MuJoCo's); each world's own kinematics stage is
    brought up to date only when something reads it. Other robots take the
    split step and MuJoCo's sites."""

    def __init__(self, sims: Sequence[MujocoSim], outputs: dict[str, np.ndarray]) -> None:
        from compodsl.scene import PlanarBatch, planar_chain

        self.sims = list(sims)
        k = len(sims)
        nj = [len(s.dof_adr) for s in sims]
        joints = joint_arrays(outputs, nj, "MujocoBatch")
        self.joints = joints
        width, self.q, self.qd = joints.width, joints.q, joints.qd
        tips = np.zeros((2, k, 3))  # one buffer, so the kinematics writes both with one call
        self.tp = outputs.get("fingertip_position", tips[0])
        self.tv = outputs.get("fingertip_velocity", tips[1])
        self.n_ctrl = [s.n_ctrl for s in sims]
        self.tips = []
        for s in sims:
            tip = s.scene.robot.fingertip if s.scene.robot is not None else None
            if tip is None:
                raise ValueError("a MujocoBatch steps robots with a fingertip")
            self.tips.append(tip)
        q_views = [s.live("joint_positions") for s in sims]
        qd_views = [s.live("joint_velocities") for s in sims]
        chains = [planar_chain(s.scene.robot) for s in sims]
        self.planar = all(c is not None for c in chains) and all(v is not None for v in q_views + qd_views)
        if self.planar:
            # every world's joint angles, then every world's joint velocities: one gather, one write
            self._views = [v for v in q_views + qd_views if v is not None]
            self._flat = np.zeros(2 * sum(nj))
            self.kinematics = PlanarBatch([c for c in chains if c is not None], width)
            self.kinematics.start(self.q, self.qd, self.tp, self.tv)
        self._ctrl: np.ndarray | None = None
        self._loop: list[tuple[Any, ...]] = []
        self._quiet = True  # after the last step, every joint value finite and |(q, qd)| (planar; else |qd|) < 1e4

    def step(self, ctrl: np.ndarray) -> None:
        """Step every world with its row of `ctrl` (its first `n_ctrl` entries),
        writing the robot state into the output arrays."""
        if ctrl is not self._ctrl:
            self._bind(ctrl)
        if not self.planar:
            for j, (s, row, tip) in enumerate(self._loop):
                s.step(row)
                n = len(s.dof_adr)
                self.q[j, :n] = s.qpos()
                self.qd[j, :n] = s.qvel()
                self.tp[j] = s.site_position(tip)
                self.tv[j] = s.site_velocity(tip)
            self._quiet = float(np.vdot(self.qd, self.qd)) < 1e8
            return
        step = mujoco.mj_step
        for s, m, d, c, row, n in self._loop:
            c[:] = row
            step(m, d, n)
            s._fresh = False
        flat = np.concatenate(self._views, out=self._flat)
        self.joints.write(flat)
        # the batch's fault check, made here so that the kinematics knows the values are finite
        self._quiet = float(np.vdot(flat, flat)) < 1e8
        self.kinematics.write(finite=self._quiet)

    def _bind(self, ctrl: np.ndarray) -> None:
        """Views fixed for the loop: each world's control row and MjData (no indexing in the hot loop)."""
        self._ctrl = ctrl
        if self.planar:
            self._loop = [(s, s.model, s.data, s._ctrl_view, ctrl[j, :nu], s.substeps)
                          for j, (s, nu) in enumerate(zip(self.sims, self.n_ctrl, strict=True))]
        else:
            self._loop = [(s, ctrl[j, :nu], tip)
                          for j, (s, nu, tip) in enumerate(zip(self.sims, self.n_ctrl, self.tips, strict=True))]

    def faults(self) -> dict[int, str]:
        """The check `step` made over the batch's joint values; the worlds are
        looked at one by one only when it fails."""
        if self._quiet:
            return {}
        return {j: f for j, s in enumerate(self.sims) if (f := s.faulted()) is not None}


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """A contiguous index array as a slice (a view, no copy), else the array itself."""
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx
