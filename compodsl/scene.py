"""Scene lowering: one world of a universe -> a backend-neutral scene.

Takes the IR (a loaded `ir.Spec`), a universe and a world, and returns a
`Scene`: the world's elements with their validated parameters
(`compodsl.evaluate.params`), each lowered to rigid bodies, joints, geoms,
sites and actuators in one convention (SI units, radians, quaternions `wxyz`,
explicit inertia), hierarchical names `world/element[/part]`, and the spec
span of every name. Backends translate these primitives one to one; what
differs between engines is normalised in the backend, never here.

Seeded placement lives here too (`Scene.sample`), so every backend starts an
episode from the same `InitialState` for the same seed.

Element kinds are lowered by functions registered with `@lowering(kind)`; a
kind without one is reported by `compodsl.backend.check_scene` as unsupported.
"""

from __future__ import annotations

import cmath
import dataclasses
import functools
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from compodsl import ir, registry
from compodsl.errors import CompoError, Diagnostic
from compodsl.evaluate import nested_params, owner_of, settings_model
from compodsl.evaluate import params as _params
from compodsl.spans import Span
from compodsl.vocabulary.types import CallValue, DeclRef
from compodsl.worlds import World, WorldSpace, universes

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # w, x, y, z: the core's (and MuJoCo's) order
Rgba = tuple[float, float, float, float]

IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)
# Rotation taking a shape's local z axis onto x (capsules and cylinders lie along z).
Z_TO_X: Quat = (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0)
DENSITY = 1000.0  # kg/m^3, for masses the spec does not give
CONDITION_SEED = 0xC0D1  # seeds the fixed layouts of `conditions = N`, apart from episode seeds

# Collision classes. Ground touches objects; robot links touch objects (not the
# ground they hover over, not each other); objects touch everything solid;
# sliders (objects whose height their joints hold, such as a block that slides
# without turning) touch robots and objects but not the ground; "none" is
# visual only. Each backend turns these into its own filter bits.
Collision = Literal["none", "ground", "robot", "object", "slider"]


# ---- primitives ------------------------------------------------------------------
@dataclass(frozen=True)
class Geom:
    """A shape. Sizes: box half extents (3); sphere radius (1); capsule and
    cylinder (radius, half length along local z)."""

    name: str
    shape: Literal["box", "sphere", "capsule", "cylinder"]
    size: tuple[float, ...]
    pos: Vec3 = (0.0, 0.0, 0.0)
    quat: Quat = IDENTITY
    rgba: Rgba = (0.5, 0.5, 0.5, 1.0)
    collision: Collision = "object"
    friction: float = 1.0


@dataclass(frozen=True)
class Inertial:
    """Mass properties in the body frame, given explicitly to every backend."""

    mass: float
    diag: Vec3
    com: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Joint:
    """A body's joint to its parent. `planar`: two slides, along the body frame's x
    and then y (no rotation), that backends name `<name>/x` and `<name>/y`."""

    name: str
    type: Literal["hinge", "slide", "planar", "free"]
    axis: Vec3 = (0.0, 0.0, 1.0)
    range: tuple[float, float] | None = None  # radians (hinge) or metres (slide)
    damping: float = 0.0


@dataclass(frozen=True)
class Site:
    name: str
    pos: Vec3


@dataclass(frozen=True)
class Body:
    """A rigid body. No joint: welded to its parent. No inertial: static."""

    name: str
    pos: Vec3 = (0.0, 0.0, 0.0)
    quat: Quat = IDENTITY
    joint: Joint | None = None
    geoms: tuple[Geom, ...] = ()
    sites: tuple[Site, ...] = ()
    children: tuple[Body, ...] = ()
    inertial: Inertial | None = None

    def walk(self) -> Iterator[Body]:
        yield self
        for c in self.children:
            yield from c.walk()


@dataclass(frozen=True)
class Actuator:
    """A joint actuator. `torque`: ctrl is the torque. `position`: a PD servo
    with gain `kp` (and `kv`) whose force is clipped to `force_range`."""

    name: str
    joint: str
    mode: Literal["torque", "position"]
    ctrl_range: tuple[float, float]
    force_range: tuple[float, float]
    kp: float = 0.0
    kv: float = 0.0


@dataclass(frozen=True)
class Camera:
    name: str
    width: int
    height: int
    pos: Vec3
    look_at: Vec3
    up: Vec3
    fovy: float  # degrees, vertical
    near: float = 0.01
    far: float = 10.0

    @property
    def quat(self) -> Quat:
        """Orientation of a camera frame looking along its -z with y up (MuJoCo's)."""
        f = _unit(np.subtract(self.look_at, self.pos))
        r = _unit(np.cross(f, self.up))
        u = np.cross(r, f)
        return mat_to_quat(np.stack([r, u, -f], axis=1))

    def project(self, point: Vec3) -> tuple[float, float]:
        """Pixel (column, row) of a world point, row 0 at the top."""
        f = _unit(np.subtract(self.look_at, self.pos))
        r = _unit(np.cross(f, self.up))
        u = np.cross(r, f)
        d = np.subtract(point, self.pos)
        depth = float(d @ f)
        scale = (self.height / 2) / math.tan(math.radians(self.fovy) / 2)
        col = self.width / 2 + scale * float(d @ r) / depth
        row = self.height / 2 - scale * float(d @ u) / depth
        return col, row


@dataclass(frozen=True)
class Light:
    name: str
    pos: Vec3
    direction: Vec3
    diffuse: float


@dataclass(frozen=True)
class Placement:
    """Where an element's root body starts: fixed, or uniform in a box."""

    low: Vec3
    high: Vec3
    min_separation: float = 0.0

    @property
    def fixed(self) -> bool:
        return self.low == self.high


# ---- the scene ----------------------------------------------------------------------
@dataclass(frozen=True)
class SceneElement:
    """One declared element of the world, lowered."""

    name: str  # as declared: `red_block`
    path: str  # hierarchical: `arm3/red/red_block`
    kind: str
    role: str
    params: registry.Params
    span: Span | None
    body: Body | None = None
    actuators: tuple[Actuator, ...] = ()
    placement: Placement | None = None
    camera: Camera | None = None
    light: Light | None = None
    fingertip: str | None = None  # site name, for robots
    mount: Literal["fingertip"] | None = None  # tools such as a peg ride on the robot's fingertip
    parent: str | None = None  # body the element is welded to (set by `lower` from `mount`); None: the world
    rests_on: str | None = None  # element this one starts on top of (a closed lid on its box)
    offset: Vec3 = (0.0, 0.0, 0.0)  # start position relative to `rests_on`
    unsupported: str | None = None  # why these parameters of a known kind cannot be lowered

    @property
    def free(self) -> bool:
        return self.body is not None and self.body.joint is not None and self.body.joint.type == "free"

    @property
    def joints(self) -> list[Joint]:
        return [b.joint for b in self.body.walk() if b.joint is not None] if self.body else []


@dataclass(frozen=True)
class Task:
    kind: str
    params: registry.Params
    span: Span | None
    target: str | None  # the element the task is about (`reach(target = x)`)
    elements: dict[str, str]  # every element-valued parameter -> element name


@dataclass(frozen=True)
class Settings:
    gravity: float
    timestep: float
    control_dt: float
    horizon: int
    conditions: int | None = None  # `conditions = N`: episodes start from N fixed layouts

    @property
    def substeps(self) -> int:
        return max(1, round(self.control_dt / self.timestep))


@dataclass(frozen=True)
class ObservationField:
    """One field of an observation group: `intrinsic qpos = joint_positions()`."""

    group: str
    side: Literal["intrinsic", "extrinsic"]
    name: str
    kind: str
    params: registry.Params
    span: Span | None


@dataclass(frozen=True)
class CostTerm:
    side: Literal["intrinsic", "extrinsic"]
    name: str
    expr: ir.Value
    owner: ir.Spec = field(repr=False)
    span: Span | None = None


@dataclass(frozen=True)
class InitialState:
    """Start of an episode: root positions of placed elements (and joint angles)."""

    positions: dict[str, Vec3]
    qpos: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Scene:
    world: str
    universe: str
    elements: tuple[SceneElement, ...]
    settings: Settings
    task: Task | None
    observations: tuple[ObservationField, ...]
    costs: tuple[CostTerm, ...]
    spans: dict[str, Span]  # every emitted name -> the spec span it came from

    @property
    def robot(self) -> SceneElement | None:
        return next((e for e in self.elements if e.role == "robot"), None)

    @property
    def cameras(self) -> list[Camera]:
        return [e.camera for e in self.elements if e.camera is not None]

    @property
    def lights(self) -> list[Light]:
        return [e.light for e in self.elements if e.light is not None]

    @property
    def bodies(self) -> list[SceneElement]:
        return [e for e in self.elements if e.body is not None]

    def element(self, name: str) -> SceneElement:
        for e in self.elements:
            if e.name == name or e.path == name:
                return e
        raise KeyError(name)

    def camera(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name in (name, f"{self.world}/{name}"):
                return c
        raise KeyError(name)

    @property
    def actuators(self) -> list[Actuator]:
        return [a for e in self.elements for a in e.actuators]

    def span_of(self, name: str) -> Span | None:
        """The spec span of an emitted name, or of its nearest named ancestor."""
        while name:
            if name in self.spans:
                return self.spans[name]
            name = name.rpartition("/")[0]
        return None

    def sample(self, rng: np.random.Generator) -> InitialState:
        """Seeded placement: each placed element in declaration order, uniform in
        its box, re-drawn (up to 100 times) until `min_separation` from those
        placed before it holds."""
        positions: dict[str, Vec3] = {}
        for e in self.elements:
            p = e.placement
            if p is None or e.body is None:
                continue
            pos = _draw(rng, p)
            for _ in range(100):
                if p.min_separation <= 0 or all(
                    math.dist(pos[:2], q[:2]) >= p.min_separation for q in positions.values()
                ):
                    break
                pos = _draw(rng, p)
            positions[e.name] = pos
        for e in self.elements:
            if e.rests_on is not None and e.rests_on in positions:
                base = positions[e.rests_on]
                positions[e.name] = (base[0] + e.offset[0], base[1] + e.offset[1], base[2] + e.offset[2])
        return InitialState(positions)

    def layout(self, condition: int) -> InitialState:
        """Layout `condition` (modulo N) of a universe with `conditions = N`:
        drawn once from the placements with a seed of its own, so every world
        with this scene starts condition k from the same layout (the held-out
        world included), as guided policy search's initial conditions."""
        n = self.settings.conditions
        if not n:
            raise ValueError(f"world {self.world} has no `conditions`: its episodes draw fresh layouts")
        return self.sample(np.random.default_rng((CONDITION_SEED, condition % n)))

    def default_state(self) -> InitialState:
        """Every placed element at the centre of its box (for export and golden files)."""
        out: dict[str, Vec3] = {}
        for e in self.elements:
            if e.placement is not None and e.body is not None:
                lo, hi = np.array(e.placement.low), np.array(e.placement.high)
                out[e.name] = _vec3((lo + hi) / 2)
        for e in self.elements:
            if e.rests_on is not None and e.rests_on in out:
                out[e.name] = _vec3(np.add(out[e.rests_on], e.offset))
        return InitialState(out)


def _draw(rng: np.random.Generator, p: Placement) -> Vec3:
    return _vec3(rng.uniform(p.low, p.high))


# ---- lowering from the IR -----------------------------------------------------------
def params(call: ir.Call, spec: ir.Spec) -> registry.Params:
    """`compodsl.evaluate.params`, with a validation failure as a diagnostic at the call."""
    from pydantic import ValidationError

    try:
        return _params(call, spec)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first.get("loc", ())) or call.fn
        raise CompoError(Diagnostic("E404", f"cannot evaluate `{call.fn}(...)` for the scene: `{where}`: "
                                    f"{first.get('msg', e)}", call.span,
                                    "the front end accepted this call; its value could not be bound here")) from None


def lower(spec: ir.Spec, world: World | str, universe: str | None = None) -> Scene:
    """The scene of one world of a universe (the spec's first universe by default)."""
    u = find_universe(spec, universe)
    space = WorldSpace(spec, u)
    w = space.world(world) if isinstance(world, str) else world
    us = settings_model("universe", u.settings, spec)
    # The task comes first: a task may bring its own scene (§3.4.5).
    task: Task | None = None
    dov_elements: list[tuple[str, ir.Element, ir.Spec, Span | None]] = []
    for ref, dov, value_name in zip(u.dovs, space.dov_decls, w.values, strict=True):
        dv = next(v for v in dov.values if v.name == value_name)
        val = dv.value
        home = owner_of(spec, ref.target)  # a DoV declared in a library names things of that library
        if isinstance(val, ir.Ref) and isinstance(d := home.lookup(val.target), ir.Element):
            dov_elements.append((d.name, d, owner_of(home, val.target), d.span or dv.span))
        elif isinstance(val, ir.Call) and (k := registry.get(val.fn)) is not None:
            if k.role in ("robot", "element", "camera"):
                el = ir.Element.make(role=k.role, name=dv.name, value=val, span=dv.span)
                dov_elements.append((dv.name, el, home, dv.span))
            elif k.role == "task":
                task = _task(val, home, dv.span, space, w)
    # A universe may fix the robot or the task instead of varying it in a DoV.
    fixed_robot = getattr(us, "robot", None)
    if isinstance(fixed_robot, DeclRef) and isinstance(d := spec.lookup(fixed_robot.target), ir.Element):
        dov_elements.append((d.name, d, owner_of(spec, fixed_robot.target), d.span))
    fixed_task = _setting_call(u, "task")
    if task is None and fixed_task is not None:
        task = _task(fixed_task, spec, fixed_task.span, space, w)
    scene_ref: DeclRef | None = us.scene  # type: ignore[attr-defined]
    task_scene = getattr(task.params, "scene", None) if task is not None else None
    if isinstance(task_scene, DeclRef):
        scene_ref = task_scene
    if scene_ref is None:
        raise CompoError(Diagnostic("E400", f"world `{w.name}` has no scene", u.span,
                                    "give the universe `scene = ...`, or give its task `scene = ...`"))
    scene_decl = spec.lookup(scene_ref.target)
    if not isinstance(scene_decl, ir.Scene):
        raise CompoError(Diagnostic("E401", f"`{scene_ref.target}` is not a scene", scene_ref.span))
    scene_owner = owner_of(spec, scene_ref.target)
    ss = settings_model("scene", scene_decl.settings, scene_owner)

    decls: list[tuple[str, ir.Element, ir.Spec, Span | None]] = []
    for m in scene_decl.members:
        d = scene_owner.lookup(m.target)
        if isinstance(d, ir.Element):
            decls.append((d.name, d, owner_of(scene_owner, m.target), d.span or m.span))
    for item in dov_elements:
        if all(x[1] is not item[1] for x in decls):
            decls.append(item)

    prefix = w.name
    elements: list[SceneElement] = []
    spans: dict[str, Span] = {}
    for name, d, owner, span in decls:
        p = params(d.value, owner)
        elements.append(lower_element(d.value.fn, d.role, name, f"{prefix}/{name}", p, span))
    elements = [_size_lid(e, elements) for e in elements]
    elements = [_mount(e, elements) for e in elements]
    for el in elements:
        span = el.span
        for emitted in _names(el):
            if span is not None:
                spans[emitted] = span
    control_dt = float(us.control_dt)  # type: ignore[attr-defined]
    stated_dt = any(st.name == "control_dt" for st in u.settings)
    stated_sub = next((st.value for st in scene_decl.settings if st.name == "substeps"), None)
    if not stated_dt and isinstance(stated_sub, ir.Number):
        control_dt = float(ss.timestep) * int(stated_sub.value)  # type: ignore[attr-defined]
    settings = Settings(gravity=float(ss.gravity), timestep=float(ss.timestep),  # type: ignore[attr-defined]
                        control_dt=control_dt, horizon=int(us.horizon),  # type: ignore[attr-defined]
                        conditions=us.conditions)  # type: ignore[attr-defined]
    _check_substeps(settings, scene_decl, u)
    return Scene(
        world=w.name, universe=u.name, elements=tuple(elements), settings=settings, task=task,
        observations=tuple(_observations(spec, us.observe)),  # type: ignore[attr-defined]
        costs=tuple(_costs(spec, us.cost)),  # type: ignore[attr-defined]
        spans=spans,
    )


def _size_lid(el: SceneElement, elements: list[SceneElement]) -> SceneElement:
    """A lid takes its plate from its box: outer size plus overhang, on top when closed."""
    if el.kind != "lid" or el.body is None:
        return el
    box = next((e for e in elements if e.name == el.rests_on), None)
    if box is None or box.kind != "box":
        raise CompoError(Diagnostic("E407", f"lid `{el.name}` names `{el.rests_on}`, which is not a box of this world",
                                    el.span, "name a `box(...)` element of the same scene"))
    p, bp = el.params, box.params
    t = float(p.thickness) / 2  # type: ignore[attr-defined]
    ov = float(p.overhang)  # type: ignore[attr-defined]
    wall = float(bp.wall)  # type: ignore[attr-defined]
    bx, by, bz = (float(v) for v in bp.size)  # type: ignore[attr-defined]
    half = (bx / 2 + wall + ov, by / 2 + wall + ov, t)
    geom = Geom(f"{el.path}/geom", "box", half, rgba=tuple(p.color))  # type: ignore[attr-defined]
    body = Body(el.body.name, joint=el.body.joint, geoms=(geom,), inertial=box_inertial(float(p.mass), half))  # type: ignore[attr-defined]
    if p.closed:  # type: ignore[attr-defined]
        return dataclasses.replace(el, body=body, offset=(0.0, 0.0, bz + wall + t))
    return dataclasses.replace(el, body=body, rests_on=None, placement=Placement((0.3, 0.0, t), (0.3, 0.0, t)))


def _check_substeps(s: Settings, scene: ir.Scene, u: ir.Universe) -> None:
    """A control step must be a whole number of physics steps, and agree with
    the scene's `substeps` where the spec states both (a scene's `substeps`
    alone sets control_dt = timestep * substeps)."""
    ratio = s.control_dt / s.timestep
    where = next((st.span for st in u.settings if st.name == "control_dt"), u.span)
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise CompoError(Diagnostic(
            "E408", f"control_dt = {s.control_dt} is not a whole number of physics steps of {s.timestep} s "
            f"(scene `{scene.name}`)", where,
            f"use control_dt = {max(1, round(ratio)) * s.timestep:g}, or a timestep that divides {s.control_dt}"))
    stated = next((st for st in scene.settings if st.name == "substeps"), None)
    if stated is not None and isinstance(stated.value, ir.Number) and int(stated.value.value) != s.substeps:
        raise CompoError(Diagnostic(
            "E409", f"scene `{scene.name}` says substeps = {stated.value.value}, but control_dt / timestep = "
            f"{s.control_dt} / {s.timestep} = {s.substeps}", stated.span,
            f"write substeps = {s.substeps}, or drop it (it follows from control_dt and timestep)"))


def _setting_call(u: ir.Universe, name: str) -> ir.Call | None:
    for st in u.settings:
        if st.name == name and isinstance(st.value, ir.Call):
            return st.value
    return None


def _mount(el: SceneElement, elements: list[SceneElement]) -> SceneElement:
    """Weld a tool to the robot body that carries the fingertip, at the fingertip."""
    if el.mount is None or el.body is None:
        return el
    for r in elements:
        if r.fingertip is not None and r.body is not None:
            for b in r.body.walk():
                for s in b.sites:
                    if s.name == r.fingertip:
                        body = Body(el.body.name, s.pos, el.body.quat, None, el.body.geoms, el.body.sites,
                                    el.body.children, el.body.inertial)
                        return dataclasses.replace(el, body=body, parent=b.name)
    raise CompoError(Diagnostic("E406", f"`{el.name}` mounts on a robot's fingertip, but world has no robot with one",
                                el.span, "add a robot (e.g. a planar_arm) to the world"))


def find_universe(spec: ir.Spec, name: str | None = None) -> ir.Universe:
    us = universes(spec)
    if not us:
        raise CompoError(Diagnostic("E402", f"{spec.file} declares no universe", None,
                                    "a scene is built for a world of a universe: declare `universe u = a * b { ... }`"))
    if name is None:
        return us[0]
    for u in us:
        if u.name == name:
            return u
    raise CompoError(Diagnostic("E403", f"no universe `{name}`", None, "universes: " + ", ".join(u.name for u in us)))


# Which element-valued parameter of a task is its goal (for `target_position()`), and which
# the object it moves (for `object_position()` without an argument).
GOAL_FIELDS = ("target", "goal", "hole", "drawer", "into", "to", "object")
OBJECT_FIELDS = ("block", "drawer", "object", "peg")

# The observations that read the world's task: the task parameters one of which it needs, and
# what to do when a task has none (E442, from shape inference for every task of a universe and
# from the env of one world).
TASK_READS = {
    "target_position": (GOAL_FIELDS, "observe the goal only in universes whose every task has one"),
    "object_position": (OBJECT_FIELDS, "name the element, `object_position(my_block)`, or observe the "
                        "task's object only in universes whose every task moves one"),
}


def _element_refs(p: registry.Params) -> Iterator[tuple[str, DeclRef]]:
    """A task's parameters that name an element, directly or as a DoV of elements."""
    for k, v in p.__dict__.items():
        if isinstance(v, DeclRef) and (v.decl_kind in ("dov", "element") or v.role == "element"):
            yield k, v


def task_element_fields(call: ir.Call, spec: ir.Spec) -> set[str]:
    """The names of a task's element parameters, whatever the world: all a static check
    needs to know which roles (`GOAL_FIELDS`, `OBJECT_FIELDS`) the task fills."""
    return {k for k, _ in _element_refs(params(call, spec))}


def universe_tasks(spec: ir.Spec, universe: ir.Universe) -> list[tuple[str, ir.Call, ir.Spec]]:
    """Every task a world of the universe can have, as (name, call, the spec that declares it):
    a task DoV's values, or the universe's fixed `task`. What static checks read instead of
    lowering every world (a universe may hold 10^9 of them)."""
    out = []
    for ref in universe.dovs:
        home, dov = owner_of(spec, ref.target), spec.lookup(ref.target)
        if not isinstance(dov, ir.Dov):
            continue
        for v in dov.values:
            if isinstance(v.value, ir.Call) and (k := registry.get(v.value.fn)) is not None and k.role == "task":
                out.append((v.name, v.value, home))
    fixed = _setting_call(universe, "task")
    if fixed is not None:
        out.append((fixed.fn, fixed, spec))
    return out


def _task(call: ir.Call, spec: ir.Spec, span: Span | None, space: WorldSpace, world: World) -> Task:
    """A task with its element parameters bound; a DoV-valued one names the
    world's value of that DoV (`push(block = objects)`)."""
    p = params(call, spec)
    elems: dict[str, str] = {}
    for k, v in _element_refs(p):
        if v.decl_kind == "dov" and v.target in space.dovs:
            dov = space.dov_decls[space.dovs.index(v.target)]
            dv = next(x for x in dov.values if x.name == world.value(v.target))
            elems[k] = dv.value.target.rpartition(".")[2] if isinstance(dv.value, ir.Ref) else dv.name
        elif v.decl_kind == "element" or v.role == "element":
            elems[k] = v.target.rpartition(".")[2]
    target = next((elems[f] for f in GOAL_FIELDS if f in elems), None)
    return Task(kind=call.fn, params=p, span=span, target=target, elements=elems)


def _observations(spec: ir.Spec, observe: Any) -> Iterator[ObservationField]:
    refs = observe if isinstance(observe, list) else [observe]
    for ref in refs:
        d = spec.lookup(ref.target)
        if not isinstance(d, ir.Observation):
            continue
        owner = owner_of(spec, ref.target)
        for f in d.fields:
            if not isinstance(f.value, ir.Call):
                raise CompoError(Diagnostic("E404", f"observation field `{f.name}` must be a call of an observation "
                                            "kind", f.span, "write e.g. `intrinsic qpos = joint_positions()`"))
            yield ObservationField(d.name, f.side, f.name, f.value.fn, params(f.value, owner), f.span)


def _costs(spec: ir.Spec, cost: Any) -> Iterator[CostTerm]:
    if cost is None:
        return
    d = spec.lookup(cost.target)
    if isinstance(d, ir.Cost):
        owner = owner_of(spec, cost.target)
        for t in d.terms:
            yield CostTerm(t.side, t.name, t.value, owner, t.span)


def _names(el: SceneElement) -> Iterator[str]:
    yield el.path
    if el.body is not None:
        for b in el.body.walk():
            yield b.name
            if b.joint is not None:
                yield b.joint.name
            yield from (g.name for g in b.geoms)
            yield from (s.name for s in b.sites)
    yield from (a.name for a in el.actuators)


# ---- element kinds -----------------------------------------------------------------
Lowering = Callable[[str, Any], dict[str, Any]]
LOWERINGS: dict[str, Lowering] = {}


def lowering(kind: str) -> Callable[[Lowering], Lowering]:
    """Register the lowering of an element kind to primitives (keyed by kind name)."""

    def wrap(fn: Lowering) -> Lowering:
        LOWERINGS[kind] = fn
        return fn

    return wrap


def lower_element(kind: str, role: str, name: str, path: str, p: registry.Params, span: Span | None) -> SceneElement:
    fn = LOWERINGS.get(kind)
    parts = fn(path, p) if fn is not None else {}
    return SceneElement(name=name, path=path, kind=kind, role=role, params=p, span=span, **parts)


def placement_of(value: Any, default_z: float = 0.0) -> Placement | None:
    """A `place = ...` parameter: `uniform(x=.., y=..)`, `fixed(x, y, z)`, or [x, y, z]."""
    if value is None:
        return None
    if isinstance(value, tuple):
        v = _vec3(value)
        return Placement(v, v)
    if isinstance(value, CallValue):
        p = nested_params(value)
        if value.fn == "uniform":
            z = p.z if p.z != (0.0, 0.0) else (default_z, default_z)  # type: ignore[attr-defined]
            lo = (p.x[0], p.y[0], z[0])  # type: ignore[attr-defined]
            hi = (p.x[1], p.y[1], z[1])  # type: ignore[attr-defined]
            return Placement(_vec3(lo), _vec3(hi), float(p.min_separation))  # type: ignore[attr-defined]
        if value.fn == "fixed":
            v = _vec3((p.x, p.y, p.z))  # type: ignore[attr-defined]
            return Placement(v, v)
    raise CompoError(Diagnostic("E405", f"cannot place an element with {value}", getattr(value, "span", None),
                                "use `place = uniform(x = [lo, hi], y = [lo, hi])` or `place = [x, y, z]`"))


def box_inertial(mass: float, half: Vec3, com: Vec3 = (0.0, 0.0, 0.0)) -> Inertial:
    x, y, z = (2 * h for h in half)
    k = mass / 12
    return Inertial(mass, (k * (y * y + z * z), k * (x * x + z * z), k * (x * x + y * y)), com)


def rod_inertial(mass: float, radius: float, length: float, com: Vec3) -> Inertial:
    """A solid cylinder along x (an arm link): exact enough, and identical in every backend."""
    ax = mass * radius * radius / 2
    tr = mass * (3 * radius * radius + length * length) / 12
    return Inertial(mass, (ax, tr, tr), com)


def _half(size: float | tuple[float, ...]) -> Vec3:
    if isinstance(size, (int, float)):
        return (size / 2, size / 2, size / 2)
    return _vec3(tuple(s / 2 for s in size))


@lowering("planar_arm")
def _planar_arm(path: str, p: Any) -> dict[str, Any]:
    """N links on z-axis hinges in the xy plane; fingertip site at the last link's end."""
    r = float(p.link_radius)
    limit = math.radians(float(p.joint_range))
    rng = (-limit, limit) if limit < math.pi * 2 else None
    body: Body | None = None
    actuators: list[Actuator] = []
    n = len(p.links)
    for i in reversed(range(n)):
        length = float(p.links[i])
        mass = DENSITY * math.pi * r * r * length
        pos = _vec3(p.base) if i == 0 else (float(p.links[i - 1]), 0.0, 0.0)
        sites = (Site(f"{path}/fingertip", (length, 0.0, 0.0)),) if i == n - 1 else ()
        body = Body(
            name=f"{path}/link{i}", pos=pos,
            joint=Joint(f"{path}/joint{i}", "hinge", (0.0, 0.0, 1.0), rng, float(p.damping)),
            geoms=(Geom(f"{path}/link{i}/geom", "capsule", (r, length / 2), (length / 2, 0.0, 0.0), Z_TO_X,
                        tuple(p.color), "robot"),),
            sites=sites, children=(body,) if body is not None else (),
            inertial=rod_inertial(mass, r, length, (length / 2, 0.0, 0.0)),
        )
    tl = float(p.torque_limit)
    for i in range(n):
        if p.control == "torque":
            actuators.append(Actuator(f"{path}/motor{i}", f"{path}/joint{i}", "torque", (-tl, tl), (-tl, tl)))
        else:
            lo, hi = rng or (-math.pi, math.pi)
            actuators.append(Actuator(f"{path}/servo{i}", f"{path}/joint{i}", "position", (lo, hi), (-tl, tl),
                                      kp=10.0 * tl, kv=tl))
    return {"body": body, "actuators": tuple(actuators), "fingertip": f"{path}/fingertip"}


@lowering("floor")
def _floor(path: str, p: Any) -> dict[str, Any]:
    """A thin static slab whose top face is z = 0 (a slab, not an infinite
    plane, so that both engines collide with the same finite shape)."""
    hx, hy = (float(s) / 2 for s in p.size)
    geom = Geom(f"{path}/geom", "box", (hx, hy, 0.01), (0.0, 0.0, -0.01), IDENTITY, tuple(p.color), "ground")
    return {"body": Body(f"{path}", geoms=(geom,))}


@lowering("block")
def _block(path: str, p: Any) -> dict[str, Any]:
    """A box. Fixed blocks are landmarks the arm moves over (no contact, as in the
    colour-reach models); free blocks collide and can be pushed: on a free joint
    (resting on the floor, slowed by its friction) or, with `rotate = false`, on a
    planar joint that slides without turning, slowed by its damping (the GPS
    models' two slide joints)."""
    half = _half(p.size)
    free = bool(p.free)
    turns = free and bool(p.rotate)
    collision: Collision = "none" if not free else "object" if turns else "slider"
    geom = Geom(f"{path}/geom", "box", half, rgba=tuple(p.color), collision=collision, friction=float(p.friction))
    joint = (None if not free else Joint(f"{path}/free", "free") if turns
             else Joint(f"{path}/planar", "planar", damping=float(p.damping)))
    body = Body(path, geoms=(geom,), joint=joint, inertial=box_inertial(float(p.mass), half) if free else None)
    return {"body": body, "placement": placement_of(p.place, half[2] if free else 0.0)}


@lowering("target")
def _target(path: str, p: Any) -> dict[str, Any]:
    """A visual marker: a flat square just above the floor, or a sphere."""
    s = float(p.size) / 2
    if p.shape == "sphere":
        geom = Geom(f"{path}/geom", "sphere", (s,), rgba=tuple(p.color), collision="none")
    else:
        geom = Geom(f"{path}/geom", "box", (s, s, 0.002), (0.0, 0.0, 0.002), rgba=tuple(p.color), collision="none")
    return {"body": Body(path, geoms=(geom,)), "placement": placement_of(p.place)}


@lowering("camera")
def _camera(path: str, p: Any) -> dict[str, Any]:
    pos, at = _vec3(p.position), _vec3(p.look_at)
    f = _unit(np.subtract(at, pos))
    up = _vec3(getattr(p, "up", (0.0, 1.0, 0.0)))
    if np.linalg.norm(np.cross(f, up)) < 1e-6:  # up along the view: pick +y, or +z when looking along y
        up = (0.0, 0.0, 1.0) if abs(f[1]) > 0.99 else (0.0, 1.0, 0.0)
    if getattr(p, "mount", "fixed") != "fixed":
        return {"unsupported": "a `wrist` camera is not lowered yet; use `mount = \"fixed\"`"}
    return {"camera": Camera(path, int(p.width), int(p.height), pos, at, up, float(p.fovy),
                             float(getattr(p, "near", 0.01)), float(getattr(p, "far", 10.0)))}


@lowering("light")
def _light(path: str, p: Any) -> dict[str, Any]:
    return {"light": Light(path, _vec3(p.position), _vec3(p.direction), float(p.diffuse))}


@lowering("cube")
def _cube(path: str, p: Any) -> dict[str, Any]:
    """A small free cube resting on the floor."""
    half = _half(float(p.size))
    geom = Geom(f"{path}/geom", "box", half, rgba=tuple(p.color), friction=float(p.friction))
    body = Body(path, geoms=(geom,), joint=Joint(f"{path}/free", "free"), inertial=box_inertial(float(p.mass), half))
    return {"body": body, "placement": placement_of(p.place, half[2])}


@lowering("ball")
def _ball(path: str, p: Any) -> dict[str, Any]:
    r = float(p.radius)
    geom = Geom(f"{path}/geom", "sphere", (r,), rgba=tuple(p.color))
    k = 0.4 * float(p.mass) * r * r
    body = Body(path, geoms=(geom,), joint=Joint(f"{path}/free", "free"), inertial=Inertial(float(p.mass), (k, k, k)))
    return {"body": body, "placement": placement_of(p.place, r)}


@lowering("drawer")
def _drawer(path: str, p: Any) -> dict[str, Any]:
    """A box on a slide joint (x for `horizontal`, y for `vertical`) that can
    move `travel` metres either way, with a T-shaped handle on the face towards
    the robot's base (the -x or -y face) that the fingertip can hook."""
    hx, hy, hz = (float(v) / 2 for v in p.size)
    horizontal = p.slide == "horizontal"
    axis: Vec3 = (1.0, 0.0, 0.0) if horizontal else (0.0, 1.0, 0.0)
    color, fr = tuple(p.color), float(p.friction)
    geoms = [Geom(f"{path}/geom", "box", (hx, hy, hz), (0.0, 0.0, hz), rgba=color, friction=fr)]
    h = float(p.handle)
    if h > 0:
        t = 0.01  # handle bar half thickness
        if horizontal:
            geoms.append(Geom(f"{path}/handle", "box", (h / 2, t, t), (-hx - h / 2, 0.0, hz), rgba=color, friction=fr))
            geoms.append(Geom(f"{path}/grip", "box", (t, hy * 0.6, t), (-hx - h - t, 0.0, hz), rgba=color, friction=fr))
        else:
            geoms.append(Geom(f"{path}/handle", "box", (t, h / 2, t), (0.0, -hy - h / 2, hz), rgba=color, friction=fr))
            geoms.append(Geom(f"{path}/grip", "box", (hx * 0.6, t, t), (0.0, -hy - h - t, hz), rgba=color, friction=fr))
    travel = float(p.travel)
    body = Body(path, joint=Joint(f"{path}/slide", "slide", axis, (-travel, travel), float(p.damping)),
                geoms=tuple(geoms), inertial=box_inertial(1.0, (hx, hy, hz), (0.0, 0.0, hz)))
    return {"body": body, "placement": placement_of(p.place)}


@lowering("peg")
def _peg(path: str, p: Any) -> dict[str, Any]:
    """A cylinder continuing the robot's last link from its fingertip (mounted
    by `lower`), with a `tip` site at its far end."""
    length, r = float(p.length), float(p.radius)
    geom = Geom(f"{path}/geom", "cylinder", (r, length / 2), (length / 2, 0.0, 0.0), Z_TO_X, tuple(p.color), "robot")
    mass = DENSITY * math.pi * r * r * length
    body = Body(path, geoms=(geom,), sites=(Site(f"{path}/tip", (length, 0.0, 0.0)),),
                inertial=rod_inertial(mass, r, length, (length / 2, 0.0, 0.0)))
    return {"body": body, "mount": "fingertip"}


@lowering("hole")
def _hole(path: str, p: Any) -> dict[str, Any]:
    """A slot in the arm's plane: two side walls and a back wall, `width` apart
    and `depth` deep along +y, opening towards -y (towards the robot's base),
    with a flat marker square of `marker_color` at the opening. The element's
    position is the middle of the opening."""
    w, d, t, hz = float(p.width) / 2, float(p.depth), 0.01, 0.05
    wall = (0.2, 0.2, 0.2, 1.0)
    m = float(p.marker_size) / 2
    geoms = (
        Geom(f"{path}/left", "box", (t, d / 2, hz), (-w - t, d / 2, hz), rgba=wall),
        Geom(f"{path}/right", "box", (t, d / 2, hz), (w + t, d / 2, hz), rgba=wall),
        Geom(f"{path}/back", "box", (w + 2 * t, t, hz), (0.0, d + t, hz), rgba=wall),
        Geom(f"{path}/marker", "box", (m, m, 0.002), (0.0, 0.0, 0.002), rgba=tuple(p.marker_color), collision="none"),
    )
    return {"body": Body(path, geoms=geoms), "placement": placement_of(p.place)}


def _open_box(path: str, inner: Vec3, wall: float, color: Rgba, collision: Collision) -> tuple[Geom, ...]:
    """A floor plate and four walls around an inner (x, y, z) volume whose bottom is z = wall."""
    x, y, z = (v / 2 for v in inner)
    t = wall / 2
    return (
        Geom(f"{path}/bottom", "box", (x + wall, y + wall, t), (0.0, 0.0, t), rgba=color, collision=collision),
        Geom(f"{path}/wall_x0", "box", (t, y + wall, z), (-x - t, 0.0, wall + z), rgba=color, collision=collision),
        Geom(f"{path}/wall_x1", "box", (t, y + wall, z), (x + t, 0.0, wall + z), rgba=color, collision=collision),
        Geom(f"{path}/wall_y0", "box", (x, t, z), (0.0, -y - t, wall + z), rgba=color, collision=collision),
        Geom(f"{path}/wall_y1", "box", (x, t, z), (0.0, y + t, wall + z), rgba=color, collision=collision),
    )


@lowering("box")
def _box(path: str, p: Any) -> dict[str, Any]:
    """An open-topped free box (§6.4.2) standing on the floor."""
    inner = _vec3(p.size)
    wall = float(p.wall)
    outer = (inner[0] / 2 + wall, inner[1] / 2 + wall, (inner[2] + wall) / 2)
    body = Body(path, geoms=_open_box(path, inner, wall, tuple(p.color), "object"),
                joint=Joint(f"{path}/free", "free"), inertial=box_inertial(float(p.mass), outer, (0.0, 0.0, outer[2])))
    return {"body": body, "placement": placement_of(p.place)}


@lowering("tray")
def _tray(path: str, p: Any) -> dict[str, Any]:
    """A static open bin (§5.5). A tray from a data `file` is not lowered here."""
    if p.file is not None:
        return {"unsupported": "a tray from a data `file` is not lowered to scene primitives yet; give `size`"}
    body = Body(path, geoms=_open_box(path, _vec3(p.size), float(p.wall), tuple(p.color), "object"))
    return {"body": body, "placement": placement_of(p.place)}


@lowering("dustpan")
def _dustpan(path: str, p: Any) -> dict[str, Any]:
    """A static plate with walls on three sides, open towards -y (§4.5.5)."""
    x, y, hz, t = float(p.width) / 2, float(p.depth) / 2, float(p.wall_height) / 2, 0.005
    c = tuple(p.color)
    geoms = (
        Geom(f"{path}/plate", "box", (x, y, t), (0.0, 0.0, t), rgba=c),
        Geom(f"{path}/wall_x0", "box", (t, y, hz), (-x + t, 0.0, hz), rgba=c),
        Geom(f"{path}/wall_x1", "box", (t, y, hz), (x - t, 0.0, hz), rgba=c),
        Geom(f"{path}/wall_y1", "box", (x, t, hz), (0.0, y - t, hz), rgba=c),
    )
    return {"body": Body(path, geoms=geoms), "placement": placement_of(p.place)}


@lowering("table")
def _table(path: str, p: Any) -> dict[str, Any]:
    """A static table top at `height` on four legs."""
    x, y, h, t = float(p.size[0]) / 2, float(p.size[1]) / 2, float(p.height), 0.02
    c = tuple(p.color)
    legs = tuple(Geom(f"{path}/leg{i}", "box", (t, t, (h - 2 * t) / 2), (sx * (x - t), sy * (y - t), (h - 2 * t) / 2),
                      rgba=c) for i, (sx, sy) in enumerate(((-1, -1), (-1, 1), (1, -1), (1, 1))))
    top = Geom(f"{path}/top", "box", (x, y, t), (0.0, 0.0, h - t), rgba=c)
    return {"body": Body(path, geoms=(top, *legs)), "placement": placement_of(p.place)}


@lowering("lid")
def _lid(path: str, p: Any) -> dict[str, Any]:
    """A free plate; `lower` sizes it from its box and, when `closed`, sets it on the box."""
    return {"body": Body(path, joint=Joint(f"{path}/free", "free")), "rests_on": str(p.box).rpartition(".")[2]}


# ---- small geometry helpers --------------------------------------------------------
def _vec3(v: Any) -> Vec3:
    a = [float(x) for x in v]
    return (a[0], a[1], a[2])


def _unit(v: Any) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    return a / np.linalg.norm(a)


def mat_to_quat(m: np.ndarray) -> Quat:
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0."""
    t = float(np.trace(m))
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
    w, x, y, z = (float(c) for c in q)
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


def quat_to_rpy(q: Quat) -> Vec3:
    """wxyz quaternion -> URDF roll, pitch, yaw (fixed-axis x, y, z)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return (roll, pitch, yaw)


def wxyz_to_xyzw(q: Quat) -> tuple[float, float, float, float]:
    return (q[1], q[2], q[3], q[0])


def xyzw_to_wxyz(q: Any) -> Quat:
    return (float(q[3]), float(q[0]), float(q[1]), float(q[2]))


# ---- planar kinematics, for batches -----------------------------------------------------
@dataclass(frozen=True)
class PlanarChain:
    """A serial chain of z-axis hinges with untilted bodies (a planar arm),
    ending at its fingertip site: forward kinematics and fingertip velocity,
    exact (the engines compute the same sums) and backend-neutral, so no
    kinematics call into an engine is needed. `tip` is the plain cos/sin form
    in numpy, the reference the tests hold the engines, `PlanarBatch` (the
    batch steppers') and `fingertip` (a single env's, on Python floats) to."""

    base: np.ndarray  # (3,) world position of the root body
    offsets: np.ndarray  # (n, 3): from joint i to joint i+1 in body i's frame; the last row ends at the site

    def tip(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fingertip positions and velocities, (k, 3) each, for joint angles and velocities (k, n)."""
        theta, omega = np.cumsum(q, axis=1), np.cumsum(qd, axis=1)
        c, s = np.cos(theta), np.sin(theta)
        ox, oy, oz = self.offsets[:, 0], self.offsets[:, 1], self.offsets[:, 2]
        vx, vy = c * ox - s * oy, s * ox + c * oy
        pos = np.stack([vx.sum(1), vy.sum(1), np.full(len(q), oz.sum())], axis=1) + self.base
        vel = np.stack([-(omega * vy).sum(1), (omega * vx).sum(1), np.zeros(len(q))], axis=1)
        return pos, vel

    @functools.cached_property
    def _complex(self) -> tuple[complex, float, list[complex]]:
        return (complex(self.base[0], self.base[1]), float(self.base[2] + self.offsets[:, 2].sum()),
                [complex(x, y) for x, y, _ in self.offsets])

    def fingertip(self, q: Sequence[float], qd: Sequence[float]) -> list[float]:
        """One arm's fingertip position and velocity, six Python floats, from its
        joint angles and velocities as Python floats: a single env's per-step
        kinematics, with no numpy call (link vectors as complex numbers, as in PlanarBatch)."""
        base, z, offsets = self._complex
        tip, u, theta, omega = base, 0j, 0.0, 0.0
        exp = cmath.exp
        for qi, wi, o in zip(q, qd, offsets):
            theta += qi
            omega += wi
            d = o * exp(1j * theta)
            tip += d
            u += omega * d  # the tip velocity is i u
        return [tip.real, tip.imag, z, -u.imag, u.real, 0.0]

    def joints(self, q: Sequence[float]) -> list[complex]:
        """The joint origins, then the fingertip, in the plane (x + iy) for joint angles q."""
        base, _, offsets = self._complex
        points, theta = [base], 0.0
        for qi, o in zip(q, offsets):
            theta += qi
            points.append(points[-1] + o * cmath.exp(1j * theta))
        return points


class PlanarBatch:
    """The fingertips of many planar chains (possibly of different lengths)
    from their padded joint arrays, written in place: the batch steppers' one
    kinematics computation for all their worlds, three ufunc calls into
    buffers allocated once, however many worlds there are. A numpy call on
    arrays this small costs its dispatch, more so right after an engine's
    step has evicted numpy from the caches, so fewer calls is what makes it fast.

    Link vectors are complex numbers o = |o| e^{i phi}, so rotating a link
    by theta is multiplying by e^{i theta}: the tip is base + sum_i x_i with
    x_i = o_i e^{i theta_i} = exp(log|o_i| + i (theta_i + phi_i)), and its
    velocity sum_i (i omega_i) x_i (d/dt e^{i theta} = i omega e^{i theta}).
    Per step: (1) the joint angles and velocities summed along the chain,
    theta and omega, written into the imaginary parts of the exponents and
    of the velocity weights i omega; (2) one `exp` gives every
    exp(log|o_i| + i theta_i) = x_i e^{-i phi_i}; (3) one `matmul` of those
    against two columns per link, e^{i phi} and i omega e^{i phi}, sums the
    tips and their velocities. A chain with a bent link (phi != 0) costs one
    more call, the product i omega e^{i phi}; straight links (every shipped
    arm) need none. The base rides along as an extra link whose exponent is
    log(base) and whose velocity weight stays 0; padding links have |o| = 0,
    so exp(-inf + i theta) = 0 adds nothing. Both sums go straight into the
    outputs, and the two cumulative sums are one call, when each pair shares
    a buffer (`stacked`; the multi-world env lays them out so), else a call
    per array."""

    def __init__(self, chains: Sequence[PlanarChain], width: int) -> None:
        k, w = len(chains), width
        links = np.zeros((k, w + 1), dtype=complex)  # the links, then the base
        for j, c in enumerate(chains):
            links[j, :len(c.offsets)] = c.offsets[:, 0] + 1j * c.offsets[:, 1]
            links[j, w] = complex(c.base[0], c.base[1])
        self.height = np.array([c.base[2] + c.offsets[:, 2].sum() for c in chains], dtype=float)
        # per link: the exponent log|o| + i theta, the tip's column e^{i phi}, the velocity's
        # column i omega e^{i phi}, and (bent links only) i omega before the product
        self._terms = np.zeros((k, w + 1, 4), dtype=complex)
        with np.errstate(divide="ignore"):
            self._terms[:, :, 0] = np.log(np.abs(links)) + 0j  # padding (and a base at 0): -inf
        self._terms[:, w, 0] += 1j * np.angle(links[:, w])  # the base's phase, never overwritten
        turn = np.exp(1j * np.angle(links[:, :w]))  # e^{i phi}; 1 for straight links
        self._terms[:, :w, 1], self._terms[:, w, 1] = turn, 1.0
        self._bent = None if np.all(turn == 1.0) else turn
        self._x = np.zeros((k, 1, w + 1), dtype=complex)
        self._inputs: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
        self._outputs: tuple[np.ndarray, ...] = ()

    def start(self, q: np.ndarray, qd: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> None:
        """Bind the (k, width) joint arrays that `write` reads and the (k, 3)
        float outputs it fills, these as complex views of their (x, y)
        columns so that the sums land in them directly, and set the columns
        that never change (the tip's height, its vertical velocity)."""
        pos[:, 2] = self.height
        vel[:, 2] = 0.0
        w = q.shape[1]
        theta = self._terms[:, :w, 0].imag
        omega = self._terms[:, :w, 3 if self._bent is not None else 2].imag
        joints, sums = stacked(q, qd), stacked(theta, omega)
        assert sums is not None  # two channels of one buffer
        self._inputs = ((joints, sums),) if joints is not None else ((q, theta), (qd, omega))
        tip, velocity = _complex_xy(pos), _complex_xy(vel)
        both = stacked(tip, velocity)
        if both is not None:  # (2, k) -> the (k, 1, 2) a matmul of (k, 1, w+1) by (k, w+1, 2) writes
            self._outputs = (both.transpose(1, 0)[:, None, :],)
        else:
            self._outputs = (tip[:, None, None], velocity[:, None, None])

    def write(self, finite: bool = False) -> None:
        """The bound outputs <- fingertip positions and velocities in the plane
        for the bound joint angles and velocities. `finite`: the caller has
        checked every value is finite, so numpy's invalid-value warning
        (which a diverged world would raise; the batch reports its fault) need
        not be silenced, which costs as much as a ufunc call."""
        assert self._outputs, "PlanarBatch.start binds the arrays first"
        terms, x = self._terms, self._x
        for joints, out in self._inputs:
            np.add.accumulate(joints, axis=-1, out=out)
        if self._bent is not None:
            w = self._bent.shape[1]
            np.multiply(terms[:, :w, 3], self._bent, out=terms[:, :w, 2])
        if finite:
            np.exp(terms[:, None, :, 0], out=x)
        else:
            with np.errstate(invalid="ignore"):
                np.exp(terms[:, None, :, 0], out=x)
        if len(self._outputs) == 1:
            np.matmul(x, terms[:, :, 1:3], out=self._outputs[0])
        else:
            for c, out in enumerate(self._outputs):
                np.matmul(x, terms[:, :, 1 + c:2 + c], out=out)


def stacked(a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Two arrays of one shape, dtype and strides inside one allocation as a
    single (2, ...) view (a then b), so that one ufunc call covers both; None
    when they are not laid out so."""
    if a.shape != b.shape or a.dtype != b.dtype or a.strides != b.strides or _root(a) is not _root(b):
        return None
    gap = b.__array_interface__["data"][0] - a.__array_interface__["data"][0]
    return np.lib.stride_tricks.as_strided(a, (2, *a.shape), (gap, *a.strides))


def _root(a: np.ndarray) -> Any:
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a.base if a.base is not None else a


def _complex_xy(a: np.ndarray) -> np.ndarray:
    """A (k, 3) float array's first two columns as one complex number per row (a view)."""
    if a.dtype not in (np.float32, np.float64) or a.strides[1] != a.itemsize:
        raise ValueError(f"PlanarBatch writes (k, 3) float arrays with contiguous rows, not {a.dtype} {a.strides}")
    return a[:, :2].view(np.complex64 if a.dtype == np.float32 else np.complex128)[:, 0]


def planar_chain(robot: SceneElement | None) -> PlanarChain | None:
    """The robot as a PlanarChain, or None when it is not one."""
    if robot is None or robot.body is None or robot.fingertip is None:
        return None
    body: Body | None = robot.body
    offsets: list[Vec3] = []
    base: Vec3 = robot.body.pos
    while body is not None:
        j = body.joint
        if j is None or j.type != "hinge" or tuple(j.axis) != (0.0, 0.0, 1.0) or body.quat != IDENTITY:
            return None
        moving = [c for c in body.children if c.joint is not None]
        site = next((s for s in body.sites if s.name == robot.fingertip), None)
        if site is not None and not moving:
            offsets.append(site.pos)
            return PlanarChain(np.asarray(base, dtype=float), np.asarray(offsets, dtype=float))
        if len(moving) != 1:
            return None
        offsets.append(moving[0].pos)
        body = moving[0]
    return None
