"""Gymnasium environments for worlds, and a stepper for many worlds at once.

`make_env(spec, world, backend)` lowers the world (`compodsl.scene.lower`),
checks it against the backend's capabilities, builds it and wraps it as a
`gymnasium.Env`:

- observation space: a `Dict` with one entry per field of the universe's
  observation groups, keyed by field name (`qpos`, `ee`, `image`, ...);
  `env.groups` says which fields are intrinsic and which extrinsic;
- action space: a `Box` over the robot's actuator control ranges;
- reward: minus the sum of the universe's cost terms, each term reported in
  `info["cost"]` and per side in `info["cost_intrinsic"/"cost_extrinsic"]`;
- truncation at the universe's `horizon` control steps of `control_dt`;
  a simulator fault (NaN, divergence) truncates too, with
  `info["sim_fault"]` and a warning, never an exception;
- `reset(seed=...)` is deterministic: placement comes from the core's seeded
  sampler, so both backends start from the same state for the same seed.

`MultiWorldEnv` steps many worlds together and builds their observations and
costs as batches (one numpy operation per field for all worlds).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from compodsl import ir, registry
from compodsl.errors import CompoError, Diagnostic
from compodsl.evaluate import params
from compodsl.scene import OBJECT_FIELDS, TASK_READS, Camera, Scene, lower
from compodsl.worlds import World

if TYPE_CHECKING:  # the core never imports a simulator
    from compodsl.backend import Backend, Sim

Array = np.ndarray
F32 = np.float32


@dataclass
class Source:
    """A value read from the simulation once per step."""

    key: str
    shape: tuple[int, ...]
    read: Callable[[], Array]
    dtype: Any = F32
    low: float = -np.inf
    high: float = np.inf
    static: bool = False  # constant within an episode: read once at reset
    # An array the simulator keeps equal to the value after every step and reset
    # (`Sim.live`), so the env reads it without a call; None: call `read`.
    live: Array | None = None


def _live(sim: Sim, kind: str, name: str | None = None) -> Array | None:
    """The sim's live array for a state value, where its backend offers one (see `compodsl.backend.LiveState`)."""
    live = getattr(sim, "live", None)
    return live(kind, name) if live is not None else None


@dataclass
class Context:
    """What observation and cost builders may use."""

    scene: Scene
    sim: Sim
    ctrl: Sequence[float] | Array  # the last (clipped) control
    t: int = 0  # control steps since reset
    ctrl_sq: float = 0.0  # ctrl . ctrl, computed once per step: the action check and `torque_squared` share it
    start: dict[str, Any] = field(default_factory=dict)  # where placed elements started this episode


SourceBuilder = Callable[[Context, Any], Source]
OBSERVATIONS: dict[str, SourceBuilder] = {}


def observation(kind: str) -> Callable[[SourceBuilder], SourceBuilder]:
    """Register how an observation kind is read (keyed by kind name)."""

    def wrap(fn: SourceBuilder) -> SourceBuilder:
        OBSERVATIONS[kind] = fn
        return fn

    return wrap


def _robot_tip(ctx: Context) -> str:
    r = ctx.scene.robot
    if r is None or r.fingertip is None:
        raise CompoError(Diagnostic("E440", f"world `{ctx.scene.world}` has no robot with a fingertip to observe", None,
                                    "add a robot to the world (a DoV of robots or a robot in the scene)"))
    return r.fingertip


def _n_joints(ctx: Context) -> int:
    r = ctx.scene.robot
    return len(r.joints) if r is not None else 0


@observation("joint_positions")
def _joint_positions(ctx: Context, p: Any) -> Source:
    return Source("joint_positions", (_n_joints(ctx),), ctx.sim.qpos, live=_live(ctx.sim, "joint_positions"))


@observation("joint_velocities")
def _joint_velocities(ctx: Context, p: Any) -> Source:
    return Source("joint_velocities", (_n_joints(ctx),), ctx.sim.qvel, live=_live(ctx.sim, "joint_velocities"))


@observation("fingertip_position")
def _fingertip_position(ctx: Context, p: Any) -> Source:
    tip = _robot_tip(ctx)
    sim = ctx.sim
    return Source("fingertip_position", (3,), lambda: sim.site_position(tip), live=_live(sim, "site_position", tip))


@observation("fingertip_velocity")
def _fingertip_velocity(ctx: Context, p: Any) -> Source:
    tip = _robot_tip(ctx)
    sim = ctx.sim
    return Source("fingertip_velocity", (3,), lambda: sim.site_velocity(tip), live=_live(sim, "site_velocity", tip))


def _element_name(ctx: Context, ref: Any) -> str:
    name = str(ref).rpartition(".")[2]
    task = ctx.scene.task
    if task is not None and name not in {e.name for e in ctx.scene.elements}:
        name = task.elements.get(name, name)  # a DoV naming the world's element
    try:
        return ctx.scene.element(name).name
    except KeyError:
        raise CompoError(Diagnostic("E441", f"world `{ctx.scene.world}` has no element `{name}`",
                                    getattr(ref, "span", None), "elements: " + ", ".join(
                                        e.name for e in ctx.scene.elements))) from None


@observation("target_position")
def _target_position(ctx: Context, p: Any) -> Source:
    task = ctx.scene.task
    if task is None or task.target is None:
        what = f"its task `{task.kind}` has no goal" if task is not None else "it has no task"
        raise CompoError(Diagnostic("E442", f"`target_position()` in world `{ctx.scene.world}`: {what}", None,
                                    TASK_READS["target_position"][1]))
    name, sim = task.target, ctx.sim
    return Source("target_position", (3,), lambda: sim.element_position(name), static=_static(ctx, [name]),
                  live=_live(sim, "element_position", name))


@observation("object_position")
def _object_position(ctx: Context, p: Any) -> Source:
    if p.object is not None:
        name = _element_name(ctx, p.object)
    else:
        task = ctx.scene.task
        objs = [v for k, v in (task.elements.items() if task else []) if k in OBJECT_FIELDS]
        if not objs:
            what = f"its task `{task.kind}` manipulates no object" if task is not None else "it has no task"
            raise CompoError(Diagnostic("E442", f"`object_position()` in world `{ctx.scene.world}`: {what}", None,
                                        TASK_READS["object_position"][1]))
        name = objs[0]
    sim = ctx.sim
    return Source(f"object_position:{name}", (3,), lambda: sim.element_position(name), static=_static(ctx, [name]),
                  live=_live(sim, "element_position", name))


@observation("object_positions")
def _object_positions(ctx: Context, p: Any) -> Source:
    names = [_element_name(ctx, e) for e in p.elements]
    sim = ctx.sim
    return Source("object_positions:" + ",".join(names), (3 * len(names),),
                  lambda: np.concatenate([sim.element_position(n) for n in names]), static=_static(ctx, names))


def _static(ctx: Context, names: list[str]) -> bool:
    """Elements welded to the world (no joint anywhere) do not move during an episode."""
    for n in names:
        el = ctx.scene.element(n)
        if el.body is None or el.parent is not None or any(b.joint is not None for b in el.body.walk()):
            return False
    return True


def _camera_of(ctx: Context, ref: Any) -> Camera:
    return ctx.scene.camera(str(ref).rpartition(".")[2])


@observation("image")
def _image(ctx: Context, p: Any) -> Source:
    cam, sim = _camera_of(ctx, p.camera), ctx.sim
    return Source(f"image:{cam.name}", (cam.height, cam.width, 3), lambda: sim.render(cam), np.uint8, 0, 255)


@observation("segmentation")
def _segmentation(ctx: Context, p: Any) -> Source:
    cam, sim = _camera_of(ctx, p.camera), ctx.sim
    return Source(f"segmentation:{cam.name}", (cam.height, cam.width), lambda: sim.segmentation(cam), np.int32,
                  0, len(ctx.scene.elements))


@observation("instance_boxes")
def _instance_boxes(ctx: Context, p: Any) -> Source:
    """Boxes (x0, y0, x1, y1) in [0, 1] of the movable or marked elements the
    camera sees, from segmentation; the robot and the floor are not objects."""
    cam, sim, k = _camera_of(ctx, p.camera), ctx.sim, int(p.max)
    objects = [i + 1 for i, e in enumerate(ctx.scene.elements) if e.body is not None and e.role != "robot"
               and e.kind not in ("floor", "table")]

    def read() -> Array:
        seg = sim.segmentation(cam)
        out = np.zeros((k, 4), dtype=F32)
        j = 0
        for idx in objects:
            rows, cols = np.nonzero(seg == idx)
            if rows.size and j < k:
                out[j] = (cols.min() / cam.width, rows.min() / cam.height,
                          (cols.max() + 1) / cam.width, (rows.max() + 1) / cam.height)
                j += 1
        return out

    return Source(f"instance_boxes:{cam.name}", (k, 4), read, F32, 0.0, 1.0)


def source_of(ctx: Context, call: ir.Call, owner: ir.Spec) -> Source:
    kind = registry.get(call.fn)
    if kind is None or call.fn not in OBSERVATIONS:
        raise CompoError(Diagnostic("E421", f"`{call.fn}` is not an observation this runtime can read", call.span,
                                    "observations: " + ", ".join(sorted(OBSERVATIONS))))
    return OBSERVATIONS[call.fn](ctx, params(call, owner))


# ---- costs ------------------------------------------------------------------------------
Scalar = Callable[[], float]
CostBuilder = Callable[["CostCompiler", ir.Call], Scalar]
COSTS: dict[str, CostBuilder] = {}


def cost(kind: str) -> Callable[[CostBuilder], CostBuilder]:
    def wrap(fn: CostBuilder) -> CostBuilder:
        COSTS[kind] = fn
        return fn

    return wrap


def cost_kinds(expr: Any) -> Iterator[tuple[str, Any]]:
    """Every call in a cost expression, with its span (for capability checks)."""
    return ((c.fn, c.span) for c in ir.calls(expr))


class CostCompiler:
    """Turns a cost expression into a closure over the step's sources."""

    def __init__(self, ctx: Context, owner: ir.Spec, sources: dict[str, Source], values: dict[str, Array],
                 shaping: bool) -> None:
        self.ctx, self.owner, self.sources, self.shaping = ctx, owner, sources, shaping
        self.values = values  # the env's per-step source values, filled by `CompoEnv._observe`
        self.keys: list[str] = []  # source keys in the order the expression reads them

    def source(self, call: ir.Call) -> Callable[[], Array]:
        s = source_of(self.ctx, call, self.owner)
        self.sources.setdefault(s.key, s)
        self.keys.append(s.key)
        key, values = s.key, self.values
        return lambda: values[key]

    def compile(self, e: Any) -> Scalar:
        if isinstance(e, ir.Number):
            v = float(e.value)
            return lambda: v
        if isinstance(e, ir.Neg):
            f = self.compile(e.operand)
            return lambda: -f()
        if isinstance(e, ir.BinOp):
            a, b = self.compile(e.left), self.compile(e.right)
            op = ir.BINARY_OPS[e.op]
            return lambda: op(a(), b())  # type: ignore[no-any-return]
        if isinstance(e, ir.Call) and e.fn in COSTS:
            return COSTS[e.fn](self, e)
        raise CompoError(Diagnostic("E422", f"cannot evaluate `{getattr(e, 'fn', type(e).__name__)}` in a cost",
                                    getattr(e, "span", None), "cost terms: " + ", ".join(sorted(COSTS))))


def _arg(call: ir.Call, i: int, name: str) -> Any:
    v = call.kwarg(name)
    return v if v is not None else (call.args[i] if len(call.args) > i else None)


@cost("distance")
def _distance(c: CostCompiler, call: ir.Call) -> Scalar:
    a, b = (c.source(x) for x in (_arg(call, 0, "a"), _arg(call, 1, "b")))
    if all(len(c.sources[k].shape) == 1 for k in c.keys[-2:]):
        dist = math.dist  # on Python floats: a tenth of the cost of numpy for 3-vectors
        la, lb = (_as_list(f, c.sources[k].static) for f, k in zip((a, b), c.keys[-2:], strict=True))
        return lambda: dist(la(), lb())
    sqrt = math.sqrt

    def distance() -> float:
        v = a() - b()
        return sqrt(float(np.vdot(v, v)))

    return distance


def _as_list(read: Callable[[], Array], static: bool) -> Callable[[], list[float]]:
    """A source's value as Python floats; a static source's list is made once
    per episode (its value is a new array at every reset)."""
    if not static:
        return lambda: read().tolist()  # type: ignore[no-any-return]
    memo: list[Any] = [None, []]

    def once() -> list[float]:
        v = read()
        if v is not memo[0]:
            memo[0], memo[1] = v, v.tolist()
        return memo[1]  # type: ignore[no-any-return]

    return once


@cost("torque_squared")
def _torque_squared(c: CostCompiler, call: ir.Call) -> Scalar:
    ctx = c.ctx
    return lambda: ctx.ctrl_sq


@cost("task_distance")
def _task_distance(c: CostCompiler, call: ir.Call) -> Scalar:
    """The task's own error: tip to target (reach), block to goal (push), drawer
    to its goal position (slide), peg tip to the hole's bottom (insert)."""
    task, sim = c.ctx.scene.task, c.ctx.sim
    if task is None:
        raise CompoError(Diagnostic("E443", "`task_distance()` needs a task in the world", call.span))
    el = task.elements
    if task.kind == "reach":
        tip, t = _robot_tip(c.ctx), el["target"]
        return lambda: math.dist(sim.site_position(tip), sim.element_position(t))
    if task.kind == "push":
        blk, goal = el["block"], el["goal"]
        return lambda: math.dist(sim.element_position(blk)[:2], sim.element_position(goal)[:2])
    if task.kind == "slide":
        name = el["drawer"]
        drawer = c.ctx.scene.element(name)
        axis = 0 if getattr(drawer.params, "slide", "horizontal") == "horizontal" else 1
        dist = float(task.params.distance)  # type: ignore[attr-defined]
        pull = task.params.direction == "pull"  # type: ignore[attr-defined]

        def slide() -> float:
            """Error of the drawer's displacement along its axis against `distance`
            towards the robot's base (`pull`) or away from it (`push`)."""
            pos = sim.element_position(name)
            p0 = c.ctx.start.get(name, (0.0, 0.0, 0.0))
            away = 1.0 if p0[axis] >= 0 else -1.0
            want = (-dist if pull else dist) * away
            return abs(float(pos[axis] - p0[axis]) - want)

        return slide
    if task.kind == "insert":
        peg = c.ctx.scene.element(el["peg"])
        tip = f"{peg.path}/tip" if peg.kind == "peg" else _robot_tip(c.ctx)
        hole = el["hole"]
        depth = float(task.params.depth)  # type: ignore[attr-defined]

        def insert() -> float:
            """Peg tip to the point `depth` into the slot (which runs along +y from its opening)."""
            h = sim.element_position(hole)
            return math.dist(sim.site_position(tip), (h[0], h[1] + depth, h[2]))

        return insert
    raise CompoError(Diagnostic("E443", f"`task_distance()` is not defined for task `{task.kind}`", call.span))


@cost("shaping")
def _shaping(c: CostCompiler, call: ir.Call) -> Scalar:
    term = c.compile(_arg(call, 0, "term"))
    w = call.kwarg("weight")
    weight = float(w.value) if isinstance(w, ir.Number) else 1.0
    if not c.shaping:
        return lambda: 0.0
    return lambda: weight * term()


# ---- the environment ------------------------------------------------------------------
class CompoEnv(gym.Env[dict[str, Array], Array]):
    """One world as a Gymnasium env (see the module docstring)."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, scene: Scene, sim: Sim, backend: str, render_mode: str | None = "rgb_array",
                 shaping: bool = True) -> None:
        self.scene, self.sim, self.backend = scene, sim, backend
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": max(1, round(1 / scene.settings.control_dt))}
        acts = scene.actuators
        low = np.array([a.ctrl_range[0] for a in acts], dtype=F32)
        high = np.array([a.ctrl_range[1] for a in acts], dtype=F32)
        self.action_space = gym.spaces.Box(low, high, dtype=F32)
        self._low, self._high = low.astype(np.float64), high.astype(np.float64)
        self._bounds = list(zip(self._low.tolist(), self._high.tolist(), strict=True))
        self.ctx = Context(scene, sim, [0.0] * len(acts))
        self.sources: dict[str, Source] = {}
        self.fields: list[tuple[str, str]] = []  # (field name, source key)
        self.groups: dict[str, list[str]] = {"intrinsic": [], "extrinsic": []}
        for f in scene.observations:
            if f.kind not in OBSERVATIONS:
                raise CompoError(Diagnostic("E421", f"observation `{f.kind}` has no implementation", f.span))
            try:
                s = OBSERVATIONS[f.kind](self.ctx, f.params)
            except CompoError as e:  # a reader knows the world, the field knows the spec line
                raise CompoError([replace(d, span=d.span or f.span) for d in e.diagnostics]) from None
            self.sources.setdefault(s.key, s)
            self.fields.append((f.name, s.key))
            self.groups[f.side].append(f.name)
        self.observation_space = gym.spaces.Dict({  # type: ignore[assignment]
            name: gym.spaces.Box(self.sources[key].low, self.sources[key].high, self.sources[key].shape,
                                 dtype=self.sources[key].dtype)
            for name, key in self.fields
        })
        self.costs: list[tuple[str, str, Scalar]] = []
        self._values: dict[str, Array] = {}
        for t in scene.costs:
            cc = CostCompiler(self.ctx, t.owner, self.sources, self._values, shaping)
            self.costs.append((t.name, t.side, cc.compile(t.expr)))
        self._cost_fns = [(name, side == "intrinsic", fn) for name, side, fn in self.costs]
        dynamic = [src for src in self.sources.values() if not src.static]
        for src in dynamic:
            if src.live is not None:
                self._values[src.key] = src.live  # current after every step: never read again
        self._read = [(src.key, src.read) for src in dynamic if src.live is None]
        self._read_static = [(src.key, src.read) for src in self.sources.values() if src.static]
        self._dtypes = {k: src.dtype for k, src in self.sources.items()}
        # Vector float32 fields are packed into one fresh array per step (one
        # numpy call) and handed out as views of it; other fields are copied one by one.
        self._packed: list[str] = []  # source keys, in field order
        self._fields: list[tuple[str, slice | None, str]] = []  # (field name, slice of the packed array, key)
        offset = 0
        for name, key in self.fields:
            src = self.sources[key]
            if np.dtype(src.dtype) == np.float32 and len(src.shape) == 1:
                self._packed.append(key)
                self._fields.append((name, slice(offset, offset + src.shape[0]), key))
                offset += src.shape[0]
            else:
                self._fields.append((name, None, key))
        self._per_step = {key for key, _ in self._read}
        # every field a slice of the packed array: the observation is one comprehension
        self._all_packed = [(name, sl) for name, sl, _ in self._fields] if all(
            sl is not None for _, sl, _ in self._fields) else []
        self._parts: list[Array] | None = None  # the packed values, when none of them is re-read per step
        self.t = 0
        self._horizon = scene.settings.horizon
        self._render_camera = _figure_camera(scene)

    # -- gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, Array], dict[str, Any]]:
        super().reset(seed=seed)
        # `conditions = N`: one of N fixed layouts, the caller's (options["condition"],
        # e.g. a test position) or a random one; else a fresh layout from the seed
        n = self.scene.settings.conditions
        condition = None
        if n:
            given = (options or {}).get("condition")
            condition = int(given) % n if given is not None else int(self.np_random.integers(n))
            state = self.scene.layout(condition)
        else:
            state = self.scene.sample(self.np_random)
        self.sim.reset(state)
        self.ctx.start = state.positions
        self.t = self.ctx.t = 0
        self.ctx.ctrl = [0.0] * len(self._bounds)
        self.ctx.ctrl_sq = 0.0
        for key, read in self._read_static:
            self._values[key] = read()
        self._observe()
        values = self._values
        self._parts = None if self._per_step & set(self._packed) else [values[k] for k in self._packed]
        return self._obs(), {"positions": state.positions, "condition": condition}

    def step(self, action: Array) -> tuple[dict[str, Array], float, bool, bool, dict[str, Any]]:
        ctx = self.ctx
        # Clipped on Python floats: right after physics, numpy calls on a few numbers
        # cost about twice a `tolist` and a comprehension (docs/backends.md, session 8).
        values = action.tolist() if type(action) is np.ndarray else np.asarray(action, dtype=float).tolist()
        try:
            clipped = [lo if x < lo else hi if x > hi else x for x, (lo, hi) in zip(values, self._bounds, strict=True)]
        except (TypeError, ValueError):
            raise ValueError(f"action of shape {np.shape(action)}: expected {len(self._bounds)} numbers "
                             f"(the action space is {self.action_space})") from None
        sq = math.hypot(*clipped) ** 2  # NaN stays NaN through the clip
        action_fault = not math.isfinite(sq)
        if action_fault:
            clipped = [x if math.isfinite(x) else 0.0 for x in clipped]
            sq = math.hypot(*clipped) ** 2
        ctx.ctrl, ctx.ctrl_sq = clipped, sq
        self.sim.step(clipped)
        t = self.t = ctx.t = self.t + 1
        fault = self.sim.faulted()
        if self._read:
            self._observe()
        obs = self._obs(sanitize=fault is not None)
        terms = {}
        intrinsic = extrinsic = 0.0
        for name, intrinsic_side, fn in self._cost_fns:
            v = terms[name] = fn()
            if intrinsic_side:
                intrinsic += v
            else:
                extrinsic += v
        total = intrinsic + extrinsic
        info: dict[str, Any] = {"cost": terms, "cost_intrinsic": intrinsic, "cost_extrinsic": extrinsic}
        truncated = t >= self._horizon
        if action_fault:
            info["action_fault"] = "the action had NaN or Inf entries; they were replaced by 0"
        if fault is not None or not math.isfinite(total):
            fault = fault or "the cost is NaN or Inf"
            warnings.warn(f"world {self.scene.world} ({self.backend}), step {t}: {fault}; "
                          "episode truncated", RuntimeWarning, stacklevel=2)
            info["sim_fault"] = fault
            truncated = True
            total = 0.0 if not math.isfinite(total) else total
        return obs, -total, False, truncated, info

    def render(self) -> Array:  # type: ignore[override]
        return self.sim.render(self._render_camera)

    def close(self) -> None:
        self.sim.close()

    # -- internals
    def _observe(self) -> None:
        values = self._values
        for key, read in self._read:
            values[key] = read()

    def _obs(self, sanitize: bool = False) -> dict[str, Array]:
        """Fresh arrays of the fields (vector fields are views of one fresh packed
        array, so an observation kept by the caller is never overwritten); after a
        fault, NaN and Inf become 0 so the observation stays inside its space."""
        values, dtypes = self._values, self._dtypes
        flat: Array | None = None
        if self._packed:
            parts = self._parts if self._parts is not None else [values[k] for k in self._packed]
            flat = np.concatenate(parts, dtype=F32)
            if sanitize:
                np.nan_to_num(flat, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
            if self._all_packed:
                return {name: flat[sl] for name, sl in self._all_packed}
        out = {}
        for name, sl, key in self._fields:
            if sl is not None:
                out[name] = flat[sl]  # type: ignore[index]
            else:
                v = out[name] = np.array(values[key], dtype=dtypes[key])
                if sanitize and v.dtype.kind == "f":
                    np.nan_to_num(v, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
        return out


def _figure_camera(scene: Scene) -> Camera:
    """The first declared camera, four times larger (capped at 640 x 480), or a view from above."""
    cams = scene.cameras
    if cams:
        c = cams[0]
        k = max(1, min(4, 640 // c.width, 480 // c.height))
        return Camera(c.name + "#figure", c.width * k, c.height * k, c.pos, c.look_at, c.up, c.fovy, c.near, c.far)
    return Camera(f"{scene.world}/#figure", 320, 256, (0.0, 0.0, 3.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 45.0)


# ---- front door ------------------------------------------------------------------------------
def make_env(spec: ir.Spec | str | Path, world: World | str, backend: str | Backend | None = None, *,
             universe: str | None = None, render_mode: str | None = "rgb_array", shaping: bool = True) -> CompoEnv:
    """A Gymnasium env for one world of a spec on a backend (default: mujoco).
    Raises `CompoError` (never a simulator traceback) when the world cannot be
    built on that backend."""
    from compodsl import backend as backends

    if not isinstance(spec, ir.Spec):
        import compodsl

        spec = compodsl.load(spec)
    b = backends.get_backend(backend) if backend is None or isinstance(backend, str) else backend
    own = getattr(b, "make_env", None)
    if callable(own):
        # A backend that compiles worlds itself (the crafting grid) rather than
        # from a physics scene builds its own envs.
        return own(spec, world)  # type: ignore[no-any-return]
    scene = lower(spec, world, universe)
    sim = backends.build(scene, b)
    return CompoEnv(scene, sim, b.name, render_mode=render_mode, shaping=shaping)


# Observation kinds a backend's batch stepper may gather for all its worlds at once.
BATCH_KINDS = ("joint_positions", "joint_velocities", "fingertip_position", "fingertip_velocity")
# the batch arrays laid out in one buffer each pair, the two halves of one batch write
_STATE_PAIRS = (("joint_positions", "joint_velocities"), ("fingertip_position", "fingertip_velocity"))


class _Group:
    """Worlds with the same observation shapes and action size: a contiguous
    range of rows of the multi-world env's batch arrays. `buffers` are views of
    those rows cut to the group's shapes, so every observation is a view."""

    def __init__(self, envs: list[CompoEnv], index: list[int], rows: slice, storage: dict[str, Array]) -> None:
        self.envs, self.index, self.rows = envs, np.array(index), rows
        e0 = envs[0]
        self.keys = list(e0.sources)  # same order in every env of the group (same spec, same kinds)
        self.buffers = {key: storage[key][(rows, *(slice(0, n) for n in src.shape))]
                        for key, src in e0.sources.items()}
        self.field_keys = dict(e0.fields)  # field name -> source key
        self.static = {key for key, src in e0.sources.items() if src.static}
        self.n_ctrl = len(e0._low)
        self.cost_plan = _plan_costs(e0)

    def after_reset(self, j: int) -> None:
        values = self.envs[j]._values
        for key in self.keys:
            self.buffers[key][j] = values[key]

    def closure_cost(self, j: int, ctrl: Array) -> float:
        """World j's cost from its env's own cost closures, fed the batch's values
        for this step (general cost expressions); the env's values are restored after."""
        e = self.envs[j]
        values = e._values
        saved = {key: values[key] for key in self.keys if key in values}
        for key in self.keys:
            values[key] = self.buffers[key][j]
        e.ctx.ctrl = ctrl
        e.ctx.ctrl_sq = float(ctrl @ ctrl)
        try:
            return float(sum(fn() for _, _, fn in e.costs))
        finally:
            values.update(saved)


class _Segment:
    """The rows of one backend: stepped by the backend's batch stepper
    (`Sim.batch`) where it has one, which writes the robot state straight into
    the batch arrays, else world by world."""

    def __init__(self, envs: list[CompoEnv], start: int, ctrl: Array, outputs: dict[str, Array]) -> None:
        self.envs, self.start, self.ctrl = envs, start, ctrl
        self.n_ctrl = [len(e._low) for e in envs]
        make_batch = getattr(envs[0].sim, "batch", None)
        self.batch: Any = make_batch([e.sim for e in envs], outputs) if make_batch is not None else None
        self.gathered = set(outputs) if self.batch is not None else set()

    def step(self) -> dict[int, str]:
        """Step the rows; faults by row of the batch arrays."""
        if self.batch is not None:
            self.batch.step(self.ctrl)
            faults = self.batch.faults()
            return {self.start + j: why for j, why in faults.items()} if faults else {}
        out = {}
        for j, (e, nu) in enumerate(zip(self.envs, self.n_ctrl, strict=True)):
            e.ctx.ctrl = row = self.ctrl[j, :nu]
            e.sim.step(row)
            f = e.sim.faulted()
            if f is not None:
                out[self.start + j] = f
        return out


def _plan_costs(env: CompoEnv) -> list[tuple[float, str, str]] | None:
    """(weight, source a, source b) per cost term when every term is
    `w * distance(a, b)` or `w * torque_squared()`: then costs are batch operations."""
    plan: list[tuple[float, str, str]] = []
    for t in env.scene.costs:
        w, call = _weighted_call(t.expr)
        if call is None:
            return None
        if call.fn == "torque_squared":
            plan.append((w, "", ""))
            continue
        if call.fn != "distance":
            return None
        keys = []
        for arg in (_arg(call, 0, "a"), _arg(call, 1, "b")):
            if not isinstance(arg, ir.Call):
                return None
            key = source_of(env.ctx, arg, t.owner).key
            if key not in env.sources or env.sources[key].shape != (3,):
                return None
            keys.append(key)
        plan.append((w, keys[0], keys[1]))
    return plan


class _PlannedCosts:
    """The planned costs (`_plan_costs`) of a range of rows, bound to their
    batch arrays. Every term is a weighted squared norm or the root of one:
    `w * |a - b|` of the difference a - b, `w * ctrl . ctrl` of the
    controls. Those vectors are the slots of one (terms, rows, width)
    buffer, so a step is one subtraction per distance, one `vecdot` for
    every squared norm, one `sqrt` for every distance and one product that
    weighs and sums the terms and, given `order` (world -> row), puts the
    rewards in world order: four numpy calls for a distance and an effort,
    however many rows. A numpy call on arrays this small costs its dispatch
    (docs/backends.md), so the count is the cost.

    The controls are squared where they live when the caller keeps them in
    `controls` (the buffer's last slot); `square(ctrl)` names them otherwise,
    and they are copied in each step."""

    # up to this many rows the reordering is folded into the product (its matrix grows with rows
    # squared; at 48 rows a product and an indexed read already measured faster)
    FOLD_ROWS = 32

    def __init__(self, plan: list[tuple[float, str, str]], arrays: dict[str, Array], rows: int, width: int,
                 order: Array | None = None) -> None:
        distances = [(a, b) for _, a, b in plan if a]
        efforts = [w for w, a, _ in plan if not a]  # every effort squares the same controls: one slot
        has_effort = bool(efforts)
        slots = len(distances) + has_effort
        self.vectors = np.zeros((slots, rows, max(width, 3 if distances else 0)))
        self.squares = np.zeros((slots, rows))
        self.differences = [(arrays[a], arrays[b], self.vectors[t, :, :3]) for t, (a, b) in enumerate(distances)]
        self.roots = self.squares[:len(distances)]
        self.controls = self.vectors[-1, :, :width] if has_effort else None
        self._copy: tuple[Array, Array] | None = None
        weights = -np.array([w for w, a, _ in plan if a] + ([sum(efforts)] if has_effort else []), dtype=float)
        self.order = order
        if order is not None and rows <= self.FOLD_ROWS:
            # reward[i] = sum over slots s of weights[s] * squares[s, order[i]]: one (slots * rows, rows) product
            mix = np.zeros((slots, rows, rows))
            mix[:, order, np.arange(rows)] = weights[:, None]
            self.product: tuple[Array, Array] = (self.squares.reshape(-1), mix.reshape(slots * rows, rows))
            self.order = None
        else:
            self.product = (weights, self.squares)

    def square(self, ctrl: Array) -> None:
        """The control rows to square, if they are not `controls` itself."""
        if self.controls is not None and ctrl is not self.controls:
            self._copy = (self.controls, ctrl)

    def rewards(self) -> Array:
        """Minus each row's cost (in world order where `order` was given), a fresh array."""
        for a, b, out in self.differences:
            np.subtract(a, b, out=out)
        if self._copy is not None:
            np.copyto(*self._copy)
        np.vecdot(self.vectors, self.vectors, out=self.squares)
        if len(self.roots):
            np.sqrt(self.roots, out=self.roots)
        reward = self.product[0] @ self.product[1]
        return reward if self.order is None else reward[self.order]


class MultiWorldEnv:
    """Many worlds stepped together, for data collection.

    All worlds share one set of batch arrays, one row per world, padded to the
    largest shape of each source (3- and 4-joint arms side by side, zeros in
    the padding); worlds with equal observation shapes and action sizes form a
    group, a contiguous range of rows. Per step, all controls are clipped in
    one operation, each backend's batch stepper (`Sim.batch`) steps its rows
    and writes their robot state straight into the batch arrays, and costs of
    the form `w * distance(a, b)` / `w * torque_squared()` are computed once
    for all rows (padding adds nothing to a distance or a squared torque).
    `step` returns one observation dict per world whose arrays are views into
    the batch arrays, valid until the next step (copy them to keep them);
    `groups` gives each group's arrays (`buffers`)."""

    def __init__(self, envs: Sequence[CompoEnv]) -> None:
        self.envs = list(envs)
        self.n = len(self.envs)
        self.horizon = np.array([e.scene.settings.horizon for e in self.envs])
        # the batch's step count, and per world the count at which its episode is truncated: one
        # comparison a step (a per-world step counter would take an increment too)
        self._clock = 0
        self._deadline = self.horizon.copy()
        self._first_deadline = int(self._deadline.min()) if self.n else 0
        # every world's flag False, shared and read-only: `terminated` always (no spec declares a
        # terminal state), `truncated` on the steps where no deadline is due
        self._all_false = np.zeros(self.n, dtype=bool)
        self._all_false.flags.writeable = False
        by_signature: dict[tuple[Any, ...], list[int]] = {}
        for i, e in enumerate(self.envs):
            sig = (tuple((n, e.sources[k].shape, np.dtype(e.sources[k].dtype).str) for n, k in e.fields),
                   e.action_space.shape, e.backend)
            by_signature.setdefault(sig, []).append(i)
        backends = list(dict.fromkeys(e.backend for e in self.envs))
        # groups of one backend are adjacent, so each backend's rows are one range
        signatures = sorted(by_signature, key=lambda sig: backends.index(sig[-1]))
        self.order = [i for sig in signatures for i in by_signature[sig]]  # row -> world
        self.row = np.empty(self.n, dtype=np.intp)  # world -> row
        self.row[self.order] = np.arange(self.n)
        shapes: dict[str, tuple[tuple[int, ...], Any]] = {}
        for e in self.envs:
            for key, src in e.sources.items():
                shape, dtype = shapes.get(key, (src.shape, src.dtype))
                if len(shape) != len(src.shape) or np.dtype(dtype) != np.dtype(src.dtype):
                    raise ValueError(f"source `{key}` has shape {src.shape} {np.dtype(src.dtype)} in world "
                                     f"{e.scene.world} but {shape} {np.dtype(dtype)} in another")
                shapes[key] = (tuple(max(a, b) for a, b in zip(shape, src.shape, strict=True)), dtype)
        self.storage: dict[str, Array] = {}
        for pair in _STATE_PAIRS:
            first, second = (shapes.get(key) for key in pair)
            if first is not None and first == second:
                # one buffer for both, so a batch stepper writes them with one assignment (`JointArrays`)
                # or one kinematics call (`PlanarBatch`)
                both = np.zeros((2, self.n, *first[0]), dtype=first[1])
                self.storage[pair[0]], self.storage[pair[1]] = both[0], both[1]
        self.storage |= {key: np.zeros((self.n, *shape), dtype=dtype) for key, (shape, dtype) in shapes.items()
                         if key not in self.storage}
        self.groups: list[_Group] = []
        start = 0
        for sig in signatures:
            idx = by_signature[sig]
            self.groups.append(_Group([self.envs[i] for i in idx], idx, slice(start, start + len(idx)), self.storage))
            start += len(idx)
        self._where = {int(i): (g, j) for g in self.groups for j, i in enumerate(g.index)}
        self.obs = [{name: g.buffers[key][j] for name, key in g.field_keys.items()} for g, j in
                    (self._where[i] for i in range(self.n))]
        sizes = [len(e._low) for e in self.envs]
        width = max(sizes, default=0)
        self._identity = self.order == list(range(self.n))
        # costs: every row's at once, in world order, where all groups plan the same terms; the
        # controls then live in the costs' buffer, squared where they are, when that keeps them one
        # contiguous (worlds, width) array (the distances' vectors are no wider than the controls)
        plans = [g.cost_plan for g in self.groups]
        shared = plans[0] if plans and all(p is not None and p == plans[0] for p in plans) else None
        self._rewards = (None if shared is None else
                         _PlannedCosts(shared, self.storage, self.n, width, None if self._identity else self.row))
        home = self._rewards.controls if self._rewards is not None else None
        self.ctrl = home if home is not None and home.flags.c_contiguous else np.zeros((self.n, width))
        if self._rewards is not None:
            self._rewards.square(self.ctrl)
        # else group by group, each squaring its rows of the controls where its plan allows
        self._group_rewards = [None if g.cost_plan is None or shared is not None else
                               _PlannedCosts(g.cost_plan, g.buffers, len(g.envs), g.n_ctrl) for g in self.groups]
        for g, planned in zip(self.groups, self._group_rewards, strict=True):
            if planned is not None:
                planned.square(self.ctrl[g.rows, :g.n_ctrl])
        # controls: the worlds' actions concatenated as given (world order) and clipped in one
        # operation, then scattered to their rows of `ctrl` (one indexed assignment, which also
        # puts the worlds in row order); when every world is its own row and as wide as `ctrl`,
        # the clip writes `ctrl` directly
        self._in = np.zeros(sum(sizes))
        self._low = np.concatenate([e._low for e in self.envs]) if sizes else self._in.copy()
        self._high = np.concatenate([e._high for e in self.envs]) if sizes else self._in.copy()
        if self._identity and all(n == width for n in sizes):
            self._clipped, self._scatter = self.ctrl.reshape(-1), None
        else:
            self._clipped = np.zeros(sum(sizes))
            self._scatter = np.concatenate([self.row[i] * width + np.arange(n) for i, n in enumerate(sizes)])
        self._ctrl_flat = self.ctrl.reshape(-1)
        segment: dict[str, _Segment] = {}  # backend -> its rows
        for b in backends:
            rows = [r for r, i in enumerate(self.order) if self.envs[i].backend == b]
            a, z = rows[0], rows[-1] + 1
            kinds = {key for g in self.groups for key in g.keys if g.envs[0].backend == b and key in BATCH_KINDS
                     and key not in g.static}
            segment[b] = _Segment([self.envs[i] for i in self.order[a:z]], a, self.ctrl[a:z],
                                  {key: self.storage[key][a:z] for key in kinds})
        self.segments = list(segment.values())
        # what no batch stepper gathers is read world by world
        self._reads = [(g.buffers[key], j, e.sources[key].read) for g in self.groups for j, e in enumerate(g.envs)
                       for key in g.keys if key not in g.static and key not in segment[e.backend].gathered]

    def reset(self, seed: int | None = None) -> list[dict[str, Array]]:
        """Reset every world (world i with seed + i)."""
        for i in range(self.n):
            self.reset_world(i, None if seed is None else seed + i)
        return self.obs

    def reset_world(self, i: int, seed: int | None = None) -> dict[str, Array]:
        self.envs[i].reset(seed=seed)
        g, j = self._where[i]
        g.after_reset(j)
        self._deadline[i] = self._clock + self.horizon[i]
        self._first_deadline = int(self._deadline.min())
        return self.obs[i]

    def step(self, actions: Sequence[Array]) -> tuple[list[dict[str, Array]], Array, Array, Array, dict[str, Any]]:
        """Step every world once with its action; returns (observations, rewards,
        terminated, truncated, info) with `info["faults"]` mapping world -> fault.
        The flag arrays may be shared between steps and read-only: copy one to change it."""
        if len(actions) != self.n:
            raise ValueError(f"{len(actions)} actions for {self.n} worlds")
        np.concatenate(actions, out=self._in)
        clipped = self._clipped
        np.minimum(np.maximum(self._in, self._low, out=clipped), self._high, out=clipped)
        if self._scatter is not None:
            self._ctrl_flat[self._scatter] = clipped
        faults: dict[int, str] = {}
        for seg in self.segments:
            f = seg.step()
            if f:
                faults.update({self.order[r]: why for r, why in f.items()})
        for buf, j, read in self._reads:
            buf[j] = read()
        reward = self._world_rewards()
        self._clock += 1
        # the comparison only once some world's deadline is due
        truncated = self._deadline <= self._clock if self._clock >= self._first_deadline else self._all_false
        # a NaN or Inf cost makes the sum non-finite; summed as Python floats, cheaper than a numpy reduction
        if faults or not math.isfinite(sum(reward.tolist())):
            truncated = truncated.copy()
            bad = ~np.isfinite(reward)
            reward[bad] = 0.0
            for i in np.nonzero(bad)[0].tolist():
                faults.setdefault(i, "the cost is NaN or Inf")
            for i, why in faults.items():
                warnings.warn(f"world {self.envs[i].scene.world}: {why}; episode truncated", RuntimeWarning,
                              stacklevel=2)
                truncated[i] = True
        return self.obs, reward, self._all_false, truncated, {"faults": faults}

    @property
    def t(self) -> Array:
        """Each world's steps since its reset."""
        return self._clock - (self._deadline - self.horizon)

    def _world_rewards(self) -> Array:
        """Every world's reward (minus its cost), in world order: one set of batch
        operations for all rows when every group has the same planned costs,
        else group by group."""
        if self._rewards is not None:
            return self._rewards.rewards()
        reward = np.zeros(self.n)
        for g, planned in zip(self.groups, self._group_rewards, strict=True):
            if planned is not None:
                reward[g.rows] = planned.rewards()
            else:
                ctrl = self.ctrl[g.rows, :g.n_ctrl]
                for j in range(len(g.envs)):
                    reward[g.rows.start + j] = -g.closure_cost(j, ctrl[j])
        return reward if self._identity else reward[self.row]

    def close(self) -> None:
        for e in self.envs:
            e.close()


def _weighted_call(e: Any) -> tuple[float, ir.Call | None]:
    if isinstance(e, ir.Call):
        return 1.0, e
    if isinstance(e, ir.BinOp) and e.op == "*":
        if isinstance(e.left, ir.Number) and isinstance(e.right, ir.Call):
            return float(e.left.value), e.right
        if isinstance(e.right, ir.Number) and isinstance(e.left, ir.Call):
            return float(e.right.value), e.left
    return 0.0, None


def make_multi_env(spec: ir.Spec | str | Path, worlds: Sequence[World | str], backend: str | None = None,
                   **kw: Any) -> MultiWorldEnv:
    if not isinstance(spec, ir.Spec):
        import compodsl

        spec = compodsl.load(spec)
    return MultiWorldEnv([make_env(spec, w, backend, **kw) for w in worlds])


def render_worlds(spec: ir.Spec, worlds: Sequence[str] | None, backend: str | None, out: Path, *, seed: int = 0,
                  columns: int = 4, universe: str | None = None) -> Array:
    """Render worlds at their reset state (world i with seed + i) through the
    figure camera, tiled in a labelled grid when there are several; write a PNG."""
    from compodsl import images
    from compodsl.scene import find_universe
    from compodsl.worlds import WorldSpace

    space = WorldSpace(spec, find_universe(spec, universe))
    names = list(worlds) if worlds else [w.name for w in space]
    tiles = []
    for i, name in enumerate(names):
        env = make_env(spec, space.world(name), backend, universe=space.universe.name)
        try:
            env.reset(seed=seed + i)
            tiles.append((name, space.split(space.world(name)), env.render()))
        finally:
            env.close()
    grid = tiles[0][2] if len(tiles) == 1 else images.tile(
        [(name + ("  (held out)" if split == "holdout" else ""), img) for name, split, img in tiles], columns)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(images.png(grid))
    return grid
