"""Pass 5, shape inference: observation, interface and action sizes per module.

Takes the module graph, returns a `ShapeTable`. Observation widths come from
the scene and robot kinds (a planar arm with n links has n joint positions and
n velocities; a fingertip position is 3 numbers; an image is HxWx3 from its
camera), interface widths from the producing module's pipeline, action sizes
from the robot.

Cost follows the modules, not the worlds. A shape fact is either the same in
every world or a table over the values of one DoV (`Fact`). A family indexed
by DoV D may read facts that vary with D (one shape per member) or with no
DoV; a fact that varies with another DoV E is where worlds combine: the
member would see different widths in different worlds, so that is the one
per-world check, done once per value of E and reported naming two worlds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from compodsl import ir, registry
from compodsl.errors import CompileError, Diagnostic, DiagnosticSink, did_you_mean
from compodsl.evaluate import call_data, owner_of, params, py_value, setting
from compodsl.passes.build_dags import OBS_ROOTS, ModuleGraph, expr_text
from compodsl.passes.check_coverage import Family
from compodsl.passes.layer_shapes import RULES, Shape, ShapeMismatch, fmt, other_name
from compodsl.passes.state import Compilation, find
from compodsl.scene import TASK_READS, task_element_fields, universe_tasks
from compodsl.spans import Span
from compodsl.vocabulary.types import CallValue, DeclRef
from compodsl.worlds import World

TIME_SELECTORS = ("first", "last", "t", "pre", "post", "goal", "start", "end", "prev", "next")


@dataclass(frozen=True)
class Fact:
    """A shape that is the same in every world (`dov` None) or varies with one DoV."""

    dov: str | None
    shapes: tuple[Shape, ...]

    @staticmethod
    def const(shape: Shape) -> Fact:
        return Fact(None, (shape,))

    @staticmethod
    def table(dov: str, shapes: Sequence[Shape]) -> Fact:
        if all(s == shapes[0] for s in shapes):
            return Fact(None, (shapes[0],))
        return Fact(dov, tuple(shapes))

    def at(self, index: int) -> Shape:
        return self.shapes[0] if self.dov is None else self.shapes[index]

    def describe(self, values: tuple[str, ...] | None = None) -> str:
        if self.dov is None:
            return fmt(self.shapes[0])
        names = values or tuple(str(i) for i in range(len(self.shapes)))
        return ", ".join(f"{fmt(s)} for {n}" for n, s in list(zip(names, self.shapes, strict=False))[:4])


@dataclass(frozen=True)
class RobotFacts:
    joints: int
    actions: int


def robot_facts(call: ir.Call, spec: ir.Spec) -> RobotFacts:
    """Joint and actuator counts of a robot element (kinds are in vocabulary.elements)."""
    p = params(call, spec)
    links = getattr(p, "links", None)
    if links is not None:
        return RobotFacts(len(links), len(links))
    if call.fn == "kuka_iiwa":
        # joint targets for 7 joints; cartesian: dx, dy, dz, wrist yaw, gripper; pick_place: (x0, y0, x1, y1)
        return RobotFacts(7, {"joint": 7, "cartesian": 5, "pick_place": 4}[str(getattr(p, "control", "joint"))])
    joints = getattr(p, "joints", None) or getattr(p, "dof", None)
    if joints is not None:
        n = int(joints) if not isinstance(joints, list) else len(joints)
        return RobotFacts(n, int(getattr(p, "actions", None) or n))
    raise CompileError(Diagnostic("E332", f"shape inference does not know the joints of robot kind `{call.fn}`",
                                  call.span, "give the robot kind a `links` or `joints` parameter"))


@dataclass(frozen=True)
class ObsField:
    name: str
    side: str
    fact: Fact
    call: ir.Call
    span: Span | None


# Observation kinds whose size depends on the robot, and fixed sizes of the others.
ROBOT_OBS = {"joint_positions": "joints", "joint_velocities": "joints", "joint_torques": "actions",
             "previous_action": "actions"}
FIXED_OBS = {"fingertip_position": 3, "fingertip_velocity": 3, "target_position": 3, "gripper_position": 3,
             "end_effector_position": 3, "target_velocity": 3, "object_position": 3,
             "gripper_state": 2}  # opening in [0, 1], holding flag


def _camera_shape(ref: DeclRef, spec: ir.Spec) -> Shape:
    cam = spec.lookup(ref.target)
    assert isinstance(cam, ir.Element)
    p = params(cam.value, owner_of(spec, ref.target))
    return (int(p.height), int(p.width), 3)  # type: ignore[attr-defined]


def obs_shape(call: ir.Call, spec: ir.Spec, robot: RobotFacts | None) -> tuple[Shape, bool]:
    """The shape of one observation source, and whether it depends on the robot."""
    if call.fn in ROBOT_OBS:
        if robot is None:
            raise ShapeMismatch(f"`{call.fn}()` needs a robot, and no dov or scene provides one",
                                "add a dov of robots to the universe")
        return (getattr(robot, ROBOT_OBS[call.fn]),), True
    if call.fn in FIXED_OBS:
        return (FIXED_OBS[call.fn],), False
    p = params(call, spec)
    cam = getattr(p, "camera", None)
    if call.fn == "instance_boxes":
        return (int(p.max), 4), False  # type: ignore[attr-defined]
    if isinstance(cam, DeclRef):
        h, w, _ = _camera_shape(cam, spec)
        return ((h, w, 1) if call.fn == "segmentation" else (h, w, 3)), False
    world = getattr(p, "world", None)  # a rendered element, e.g. a crafting grid
    if isinstance(world, DeclRef):
        el = spec.lookup(world.target)
        if isinstance(el, ir.Element):
            wp = params(el.value, owner_of(spec, world.target))
            if hasattr(wp, "height") and hasattr(wp, "width"):
                return (int(wp.height), int(wp.width), 3), False
    elements = getattr(p, "elements", None)
    if isinstance(elements, list):
        return (3 * len(elements),), False
    size = getattr(p, "size", None) or getattr(p, "width", None)
    if isinstance(size, int):
        return (size,), False
    raise ShapeMismatch(f"shape inference does not know the size of observation kind `{call.fn}`",
                        "give the observation kind a fixed size in compodsl.passes.infer_shapes")


@dataclass
class MemberShapes:
    """Shapes inside one bank module: its inputs, each layer's input, its output."""

    inputs: tuple[Shape, ...]
    layers: tuple[Shape, ...]
    out: Shape


@dataclass
class FamilyShapes:
    family: Family
    pipeline: ir.Pipeline
    input_names: tuple[str, ...]  # how the pipeline names each input (arch params or paths)
    input_paths: tuple[str, ...]  # where each input comes from (`obs.image`, `task`, an expression)
    members: dict[str | None, MemberShapes]  # None: the same for every member
    out: Fact
    owner: ir.Spec  # the file whose names the pipeline uses

    def member(self, value: str | None) -> MemberShapes:
        return self.members.get(value) or self.members[None]


@dataclass
class EmbeddingShapes:
    decl: ir.Embedding
    pipeline: ir.Pipeline
    inputs: tuple[Shape, ...]
    layers: tuple[Shape, ...]
    out: Shape
    names: tuple[str, ...]
    owner: ir.Spec  # the file whose names the pipeline uses

    @property
    def spatial_index(self) -> int | None:
        """Index of the `spatial_map` layer: `phi.spatial(x)` is the map there."""
        return next((i for i, layer in enumerate(self.pipeline.layers) if layer.name == "spatial_map"), None)


@dataclass
class ShapeTable:
    fields: dict[str, ObsField]
    robots: dict[str, RobotFacts]  # robot dov value -> facts
    robot_dov: str | None
    families: dict[str, FamilyShapes]
    embeddings: dict[str, EmbeddingShapes] = field(default_factory=dict)

    def action_size(self, world: World) -> int:
        if self.robot_dov is None:
            return next(iter(self.robots.values())).actions
        return self.robots[world.value(self.robot_dov)].actions


def arch_of(decl: ir.Module | ir.Embedding, spec: ir.Spec) -> tuple[ir.Pipeline, tuple[str, ...] | None, ir.Spec]:
    """The pipeline, the architecture's parameter names (None when inline) and
    the spec (file) whose names the pipeline uses."""
    if decl.pipeline is not None:
        return decl.pipeline, None, spec
    assert decl.arch is not None
    a = spec.lookup(decl.arch.target)
    assert isinstance(a, ir.Arch)
    return a.pipeline, a.params, owner_of(spec, decl.arch.target)


_LAYER_PARAMS: dict[tuple[int, int], tuple[ir.Layer, ir.Spec, registry.Params | None]] = {}


def layer_params(layer: ir.Layer, spec: ir.Spec) -> registry.Params | None:
    """The validated parameters of a layer (memoised: one pipeline serves every member)."""
    hit = _LAYER_PARAMS.get((id(layer), id(spec)))
    if hit is not None and hit[0] is layer and hit[1] is spec:
        return hit[2]
    p = _layer_params(layer, spec)
    _LAYER_PARAMS[(id(layer), id(spec))] = (layer, spec, p)
    return p


def _layer_params(layer: ir.Layer, spec: ir.Spec) -> registry.Params | None:
    kind = registry.get(layer.name)
    if kind is None:
        return None
    value = CallValue(layer.name, "layer", tuple(py_value(a, spec) for a in layer.args),
                      {k.name: py_value(k.value, spec) for k in layer.kwargs}, layer.span)
    return kind.schema.model_validate(call_data(value, kind))


class _Ctx:
    def __init__(self, names: dict[str, Shape], actions: int | None, spec: ir.Spec, root: ir.Spec) -> None:
        self.names = names
        self.actions = actions
        self.spec = spec
        self.root = root

    def slot_output(self, attention: str) -> tuple[int, int]:
        return slot_output(attention, self.spec, self.root)


    def named(self, name: str) -> Shape:
        if name in self.names:
            return self.names[name]
        raise ShapeMismatch(f"`{name}` is not an input of this module", "its inputs: " + ", ".join(self.names))

    def action_size(self) -> int:
        if self.actions is None:
            raise ShapeMismatch("`action` is sized by the robot, and this module's members serve robots with "
                                "different action sizes", "end the robot module, indexed by the robot dov, with `action`")
        return self.actions


def slot_output(attention: str, spec: ir.Spec, root: ir.Spec) -> tuple[int, int]:
    """Slots K of a declared attention and numbers per slot position (a box: 4, a centre: 2)."""
    a = spec.lookup(attention) or root.lookup(attention)
    if not isinstance(a, ir.Attention):
        raise ShapeMismatch(f"`{attention}` is not a declared attention", "declare `attention NAME { ... }`")
    k = setting(a.settings, "slots")
    pos = setting(a.settings, "position")
    slots = int(py_value(k.value, root)) if k is not None else 1
    per = 2 if pos is not None and py_value(pos.value, root) == "center" else 4
    return slots, per


def run_pipeline(pipeline: ir.Pipeline, inputs: Sequence[Shape], names: Sequence[str], spec: ir.Spec,
                 actions: int | None, root: ir.Spec | None = None) -> tuple[tuple[Shape, ...], Shape]:
    """Each layer's input shape and the output shape; raises (ShapeMismatch, layer).
    `spec` is the file the pipeline is written in, `root` the program's."""
    ctx = _Ctx(dict(zip(names, inputs, strict=False)), actions, spec, root or spec)
    s = inputs[0]
    seen = []
    for layer in pipeline.layers:
        seen.append(s)
        rule = RULES.get(layer.name)
        if rule is None:
            raise _LayerError(ShapeMismatch(f"layer `{layer.name}` has no shape rule",
                                            "add one in compodsl.passes.layer_shapes"), layer)
        try:
            s = rule(layer_params(layer, spec), s, ctx)
        except ShapeMismatch as e:
            raise _LayerError(e, layer) from None
    return tuple(seen), s


class _LayerError(Exception):
    def __init__(self, error: ShapeMismatch, layer: ir.Layer) -> None:
        self.error = error
        self.layer = layer


class ShapeInference:
    def __init__(self, c: Compilation, table: ShapeTable | None = None) -> None:
        """Start shape inference, or (given the pass's table) continue typing from it."""
        self.c = c
        self.spec = c.spec
        self.worlds = c.need_worlds()
        self.graph: ModuleGraph = c.need_graph()
        self.sink = DiagnosticSink()
        rd = self.worlds.robot_dov
        self.robot_dov = rd.name if rd is not None else None
        self.robots: dict[str, RobotFacts] = {}
        self.fields: dict[str, ObsField] = {}
        self.embeddings: dict[str, EmbeddingShapes] = {}
        self.outputs: dict[str, Fact] = {}
        if table is not None:
            self.robots = table.robots
            self.fields = table.fields
            self.embeddings = dict(table.embeddings)
            self.outputs = {fs.family.decl.output: fs.out for fs in table.families.values()}
        elif rd is not None:
            for v in rd.decl.values:
                if isinstance(v.value, ir.Call):  # a robot declared in place, in the DoV's own spec
                    self.robots[v.name] = robot_facts(v.value, rd.home)
                    continue
                target = v.value.target  # type: ignore[union-attr]
                el = find(self.spec, target)
                assert isinstance(el, ir.Element)
                self.robots[v.name] = robot_facts(el.value, owner_of(self.spec, target))
        else:
            for el, owner in self._scene_robots():
                self.robots[el.name] = robot_facts(el.value, owner)

    def _scene_robots(self) -> list[tuple[ir.Element, ir.Spec]]:
        r = setting(self.worlds.universe.settings, "robot")
        if r is not None and isinstance(r.value, ir.Ref):
            el = self.spec.lookup(r.value.target)
            if isinstance(el, ir.Element):
                return [(el, owner_of(self.spec, r.value.target))]
        s = setting(self.worlds.universe.settings, "scene")
        if s is None or not isinstance(s.value, ir.Ref):
            return []
        scene = self.spec.lookup(s.value.target)
        scene_owner = owner_of(self.spec, s.value.target)
        out = []
        if isinstance(scene, ir.Scene):
            for m in scene.members:
                el = scene_owner.lookup(m.target)
                if isinstance(el, ir.Element) and el.role == "robot":
                    out.append((el, owner_of(scene_owner, m.target)))
        return out[:1]

    # ---- observations -------------------------------------------------------
    def observe(self) -> None:
        s = setting(self.worlds.universe.settings, "observe")
        if s is None:
            return
        refs = s.value.items if isinstance(s.value, ir.List) else (s.value,)
        for r in refs:
            if not isinstance(r, ir.Ref):
                continue
            o = self.spec.lookup(r.target)
            if not isinstance(o, ir.Observation):
                continue
            owner = owner_of(self.spec, r.target)
            for f in o.fields:
                if not isinstance(f.value, ir.Call):
                    continue
                try:
                    fact = self._field_fact(f.value, owner)
                except ShapeMismatch as e:
                    self.sink.error("E333", f"observation `{f.name}`: {e.message}", f.span, e.hint)
                    continue
                if f.name in self.fields:
                    self.sink.error("E334", f"observation field `{f.name}` is declared twice", f.span,
                                    f"the first is at {self.fields[f.name].span}; rename one")
                self.fields[f.name] = ObsField(f.name, f.side, fact, f.value, f.span)
                self._check_task_reads(f, f.value, owner)

    def _check_task_reads(self, f: ir.SplitField, call: ir.Call, owner: ir.Spec) -> None:
        """`target_position()` and `object_position()` read the world's task: every task the
        universe can give must have a goal (an object it moves) for them, or a world's env
        cannot be built (E442, otherwise met only when `compodsl run` builds that world)."""
        if call.fn not in TASK_READS or getattr(params(call, owner), "object", None) is not None:
            return
        roles, hint = TASK_READS[call.fn]
        tasks = universe_tasks(self.spec, self.worlds.universe)
        bad = [f"`{name}`" + ("" if name == task.fn else f" ({task.fn})")
               for name, task, home in tasks if not task_element_fields(task, home) & set(roles)]
        if bad:
            what = ("the world's task's goal; these tasks have none" if call.fn == "target_position"
                    else "the object the world's task moves; these tasks move none")
            self.sink.error("E442", f"`{call.fn}()` reads {what}: {', '.join(bad)}", f.span, hint)

    def _field_fact(self, call: ir.Call, owner: ir.Spec) -> Fact:
        robots = list(self.robots.values())
        shape, robot_dependent = obs_shape(call, owner, robots[0] if robots else None)
        if not robot_dependent or self.robot_dov is None:
            return Fact.const(shape)
        return Fact.table(self.robot_dov, [obs_shape(call, owner, r)[0] for r in robots])

    def path_fact(self, ref: ir.Ref) -> Fact:
        """The shape of `obs.image`, `obs.intrinsic`, `ref.image.first`, `demo.action`..."""
        for a in ref.attrs:
            if a in self.fields:
                return self.fields[a].fact
        if ref.attrs and ref.attrs[-1] == "action" and "action" in self.outputs:
            return self.outputs["action"]  # the demonstrated action has the policy's action size
        if ref.target == "obs" and ref.attrs and ref.attrs[0] in ("intrinsic", "extrinsic"):
            return self._side_fact(ref.attrs[0], ref)
        images = [f for f in self.fields.values() if len(f.fact.shapes[0]) == 3]
        if ref.attrs and all(a in TIME_SELECTORS for a in ref.attrs) and len(images) == 1:
            return images[0].fact
        what = f"`{ref.text}` names no observation field of this universe"
        if not self.fields:
            raise ShapeMismatch(what, "add `observe = [...]` to the universe")
        close = did_you_mean(ref.attrs[-1], self.fields) if ref.attrs else None
        raise ShapeMismatch(what, (close + " " if close else "") + "its fields: " + ", ".join(self.fields))

    def _side_fact(self, side: str, ref: ir.Ref) -> Fact:
        fs = [f for f in self.fields.values() if f.side == side]
        if not fs:
            raise ShapeMismatch(f"`{ref.text}`: no {side} observation fields", "mark fields `" + side + "`")
        images = [f for f in fs if len(f.fact.shapes[0]) != 1]
        if images and len(fs) == 1:
            return images[0].fact
        if images:
            raise ShapeMismatch(f"`{ref.text}` mixes an image (`{images[0].name}`) with vectors ("
                                + ", ".join(f"`{f.name}`" for f in fs if f not in images) + ")",
                                "name the fields you want, e.g. " + ", ".join(f"`obs.{f.name}`" for f in fs))
        dovs = {f.fact.dov for f in fs} - {None}
        if not dovs:
            return Fact.const((sum(f.fact.shapes[0][0] for f in fs),))
        d: str = dovs.pop()  # type: ignore[assignment]
        n = len(next(f.fact.shapes for f in fs if f.fact.dov == d))
        return Fact.table(d, [(sum(f.fact.at(i)[0] for f in fs),) for i in range(n)])

    # ---- expressions (module inputs, constraints) ------------------------------
    def expr_fact(self, v: ir.Value) -> Fact:
        if isinstance(v, ir.Ref):
            if v.target in OBS_ROOTS:
                return self.path_fact(v)
            if v.attrs == ("proposals",) and isinstance(self.spec.lookup(v.target), ir.Attention):
                return Fact.const(self.proposals_shape(self.spec.lookup(v.target)))  # type: ignore[arg-type]
            if not v.attrs and v.target in self.outputs:
                return self.outputs[v.target]
            raise ShapeMismatch(f"`{v.text}` is not an observation, module output or embedding", None)
        if isinstance(v, ir.Number):
            return Fact.const(())
        if isinstance(v, ir.Neg):
            return self.expr_fact(v.operand)
        if isinstance(v, ir.BinOp):
            a, b = self.expr_fact(v.left), self.expr_fact(v.right)
            return self._binop(v, a, b)
        if isinstance(v, ir.Call) and v.declared:
            return Fact.const(self.embedding_out(v))
        if isinstance(v, ir.Call) and v.fn == "argmax" and len(v.args) == 1:
            s = self._const(self.expr_fact(v.args[0]), v.args[0])
            return Fact.const((2,) if len(s) == 3 else ())
        if isinstance(v, ir.Call) and v.fn in ("dot", "cosine") and len(v.args) == 2:
            sa, sb = (self._const(self.expr_fact(x), x) for x in v.args)
            if sa == sb and len(sa) == 1:
                return Fact.const(())
            if v.fn == "dot" and len(sa) == 1 and len(sb) == 3 and sb[2] == sa[0]:
                return Fact.const((sb[0], sb[1], 1))  # a heatmap: vector . spatial map
            raise ShapeMismatch(f"`{v.fn}` of {expr_text(v.args[0])} ({fmt(sa) if sa else 'a scalar'}) and "
                                f"{expr_text(v.args[1])} ({fmt(sb) if sb else 'a scalar'}): operands differ",
                                f"{v.fn} takes two vectors of equal width")
        if isinstance(v, ir.Call) and v.fn in ("norm",) and len(v.args) == 1:
            self.expr_fact(v.args[0])
            return Fact.const(())
        raise ShapeMismatch(f"`{expr_text(v)}` cannot be typed as a tensor", None)

    def proposals_shape(self, a: ir.Attention) -> Shape:
        """(N, D + 4): N proposals, each a feature of width D and a box."""
        prop = setting(a.settings, "proposals")
        n = 60
        if prop is not None and isinstance(prop.value, ir.Call):
            m = prop.value.kwarg("max")
            n = int(py_value(m, self.spec)) if m is not None else n
        feat = setting(a.settings, "features")
        d = self.feature_width(feat.value) if feat is not None else None
        if d is None:
            raise ShapeMismatch(f"attention `{a.name}`: cannot tell the width of its features",
                                "use `features = color_histogram(...)` or an embedding")
        return (n, d + 4)

    def feature_width(self, v: ir.Value) -> int | None:
        """D, the width of f(o_i): a fixed featurizer's size, or an embedding's on a crop."""
        crop = 64
        if isinstance(v, ir.Call) and v.fn == "color_histogram":
            b = v.kwarg("bins")
            bins = int(py_value(b, self.spec)) if b is not None else 4
            return int(bins**3)  # joint RGB histogram
        if isinstance(v, ir.Call) and v.fn == "embedding_features":
            cv = v.kwarg("crop")
            crop = int(py_value(cv, self.spec)) if cv is not None else crop
            v = v.args[0] if v.args else v.kwarg("embedding")  # type: ignore[assignment]
        if isinstance(v, ir.Ref):
            decl = self.spec.lookup(v.target)
            if isinstance(decl, ir.Embedding):
                done = self.embeddings.get(decl.name)
                shape = done.out if done is not None else self._embedding(decl, ((crop, crop, 3),))
                return shape[-1]
        return None

    def _const(self, f: Fact, v: ir.Value) -> Shape:
        if f.dov is not None:
            raise ShapeMismatch(f"`{expr_text(v)}` has a width that depends on dov `{f.dov}`",
                                "embeddings are shared by every world; feed them robot-independent inputs")
        return f.shapes[0]

    def _binop(self, v: ir.BinOp, a: Fact, b: Fact) -> Fact:
        sa, sb = self._const(a, v.left), self._const(b, v.right)
        if v.op in ("*", "/") and (sa == () or sb == ()):
            return Fact.const(sa or sb)
        if sa != sb:
            def say(s: Shape) -> str:
                return fmt(s) if s else "is a scalar"
            raise ShapeMismatch(f"operands of `{v.op}` differ: `{expr_text(v.left)}` has {say(sa)} but "
                                f"`{expr_text(v.right)}` has {say(sb)}", "arithmetic needs operands of equal width")
        return Fact.const(sa)

    def embedding_out(self, call: ir.Call) -> Shape:
        spatial = call.fn.endswith(".spatial")
        name = call.fn[: -len(".spatial")] if spatial else call.fn
        decl = self.spec.lookup(name)
        if not isinstance(decl, ir.Embedding):
            raise ShapeMismatch(f"`{name}` is not an embedding", None)
        out = self._embedding(decl, tuple(self._const(self.expr_fact(a), a) for a in call.args))
        if not spatial:
            return out
        es = self.embeddings[decl.name]
        i = es.spatial_index
        if i is None:
            raise ShapeMismatch(f"`{call.fn}`: embedding `{name}` has no `spatial_map` layer",
                                "mark the feature map to expose with `-> spatial_map` in its pipeline")
        return es.layers[i]

    def _embedding(self, decl: ir.Embedding, args: tuple[Shape, ...]) -> Shape:
        done = self.embeddings.get(decl.name)
        if done is not None:
            if done.inputs != args:
                raise ShapeMismatch(f"embedding `{decl.name}` is applied to {', '.join(map(fmt, args))} here but to "
                                    f"{', '.join(map(fmt, done.inputs))} elsewhere (one network takes one shape)",
                                    "apply it to inputs of one shape")
            return done.out
        pipeline, names, owner = arch_of(decl, self.spec)
        pnames = names if names is not None else decl.params
        if len(args) != len(pnames):
            raise ShapeMismatch(f"embedding `{decl.name}` takes {len(pnames)} input(s), given {len(args)}", None)
        try:
            layers, out = run_pipeline(pipeline, args, pnames, owner, None, self.spec)
        except _LayerError as e:
            raise ShapeMismatch(f"in embedding `{decl.name}`, layer `{e.layer.name}` at {e.layer.span}: "
                                f"{e.error.message}", e.error.hint) from None
        self.embeddings[decl.name] = EmbeddingShapes(decl, pipeline, args, layers, out, pnames, owner)
        return out

    # ---- module families ----------------------------------------------------------
    def families(self) -> dict[str, FamilyShapes]:
        out: dict[str, FamilyShapes] = {}
        for name in self.graph.order:
            fam = self.graph.families[name]
            fs = self._family(fam)
            if fs is None:
                return out
            out[name] = fs
            self.outputs[fam.decl.output] = fs.out
        return out

    def _values(self, dov: str | None) -> tuple[str, ...]:
        if dov is None:
            return ()
        info = self.worlds.dov(dov)
        assert info is not None
        return info.values

    def _family(self, fam: Family) -> FamilyShapes | None:
        decl = fam.decl
        pipeline, arch_params, owner = arch_of(decl, self.spec)
        if arch_params is not None and len(arch_params) != len(decl.inputs):
            self.sink.error("E330", f"module `{fam.name}` passes {len(decl.inputs)} input(s) to architecture "
                            f"`{decl.arch.text if decl.arch else ''}`, which takes {len(arch_params)} "
                            f"({', '.join(arch_params)})", decl.span, "pass one input per architecture parameter")
            return None
        names = list(arch_params) if arch_params is not None else [expr_text(v) for v in decl.inputs]
        values: list[ir.Value] = list(decl.inputs)
        # An inline pipeline may read an observation it does not list as an input (`concat obs.ee`).
        for layer in pipeline.layers:
            if layer.name in ("concat", "stack"):
                o = other_name(layer_params(layer, owner))
                if o not in names and o.split(".")[0] in OBS_ROOTS:
                    head, *attrs = o.split(".")
                    names.append(o)
                    values.append(ir.Ref.make(kind="ref", target=head, attrs=tuple(attrs), span=layer.span))
            if layer.name == "attention_slots":
                # the attention's proposals (features and boxes) enter under the attention's name
                att = str(layer_params(layer, owner).attention)  # type: ignore[union-attr]
                if att not in names:
                    names.append(att)
                    values.append(ir.Ref.make(kind="ref", target=att, attrs=("proposals",), span=layer.span))
        facts = []
        for v in values:
            try:
                facts.append(self.expr_fact(v))
            except ShapeMismatch as e:
                self.sink.error("E335", f"module `{fam.name}` input `{expr_text(v)}`: {e.message}",
                                v.span or decl.span, e.hint)
                return None
        for v, f in zip(values, facts, strict=False):
            if f.dov is not None and f.dov != fam.dov:
                self._varies(fam, v, f)
                return None
        needs_action = any(layer.name in ("action", "gaussian", "categorical") for layer in pipeline.layers)
        action_fact = self._action_fact()
        per_value = fam.dov is not None and (any(f.dov == fam.dov for f in facts)
                                             or (needs_action and action_fact.dov == fam.dov))
        if needs_action and action_fact.dov not in (None, fam.dov):
            self.sink.error("E336", f"module `{fam.name}` ends in `action`, whose size depends on dov "
                            f"`{action_fact.dov}` ({action_fact.describe(self._values(action_fact.dov))}), but the "
                            f"module is {'shared' if fam.dov is None else 'indexed by `' + fam.dov + '`'}",
                            decl.span, f"index the module that outputs the action by `{action_fact.dov}`")
            return None
        members: dict[str | None, MemberShapes] = {}
        keys: list[tuple[str | None, int]] = ([(v, i) for i, v in enumerate(self._values(fam.dov))]
                                              if per_value else [(None, 0)])
        for key, i in keys:
            ins = tuple(f.at(i) if f.dov is not None else f.shapes[0] for f in facts)
            actions = action_fact.at(i)[0] if needs_action and action_fact.shapes else None
            try:
                seen, out_shape = run_pipeline(pipeline, ins, names, owner, actions, self.spec)
            except _LayerError as e:
                who = fam.label(key) if key is not None else fam.name
                where = ""
                if e.layer.name in ("concat", "stack"):
                    o = other_name(layer_params(e.layer, owner))
                    if o in names and o != expr_text(values[names.index(o)]):
                        where = f" (`{o}` is `{expr_text(values[names.index(o)])}`)"
                if decl.arch is not None:
                    where += f" (module declared at {decl.span}, architecture `{decl.arch.text}`)"
                self.sink.error("E337", f"module `{who}`, layer `{e.layer.name}`: {e.error.message}{where}",
                                e.layer.span or decl.span, e.error.hint)
                return None
            members[key] = MemberShapes(ins, seen, out_shape)
        out = (Fact.table(fam.dov, [m.out for m in members.values()]) if per_value and fam.dov is not None
               else Fact.const(members[None].out))
        paths = tuple(expr_text(v) for v in values)
        return FamilyShapes(fam, pipeline, tuple(names), paths, members, out, owner)

    def _action_fact(self) -> Fact:
        if not self.robots:
            return Fact(None, ())
        if self.robot_dov is None:
            return Fact.const((next(iter(self.robots.values())).actions,))
        return Fact.table(self.robot_dov, [(r.actions,) for r in self.robots.values()])

    def _varies(self, fam: Family, v: ir.Value, f: Fact) -> None:
        assert f.dov is not None
        vals = self._values(f.dov)
        j = next(k for k in range(1, len(f.shapes)) if f.shapes[k] != f.shapes[0])
        base = self.worlds.first_with(f.dov, vals[0])
        if fam.dov is not None:
            own = base.value(fam.dov)
            base = World(base.dovs, tuple(own if d == fam.dov else x for d, x in zip(base.dovs, base.values, strict=False)))
        other = World(base.dovs, tuple(vals[j] if d == f.dov else x for d, x in zip(base.dovs, base.values, strict=False)))
        member = fam.label(base.value(fam.dov) if fam.dov else None)
        producer = ""
        if isinstance(v, ir.Ref) and not v.attrs and v.target in self.outputs:
            p = next(fs for fs in self.graph.families.values() if fs.decl.output == v.target)
            producer = f" from module `{p.name}` ({p.decl.span})"
        self.sink.error("E331", f"module `{member}` reads `{expr_text(v)}`{producer}, which is {fmt(f.shapes[0])} "
                        f"in world `{base.name}` but {fmt(f.shapes[j])} in world `{other.name}`; one network "
                        "cannot take both", v.span or fam.decl.span,
                        f"index module `{fam.name}` by `{f.dov}`, or make `{expr_text(v)}` the same size for every "
                        f"{f.dov}")


def infer_shapes(c: Compilation) -> Compilation:
    inf = ShapeInference(c)
    inf.observe()
    inf.sink.raise_if_any(CompileError)
    fams = inf.families()
    inf.sink.raise_if_any(CompileError)
    table = ShapeTable(inf.fields, inf.robots, inf.robot_dov, fams, inf.embeddings)
    return c.with_(shapes=table)


def dump(c: Compilation) -> str:
    t = c.need_shapes()
    lines = ["observations:"]
    for f in t.fields.values():
        lines.append(f"  {f.side} {f.name}: {f.fact.describe(_vals(c, f.fact.dov))}")
    if t.robots:
        lines.append("robots: " + ", ".join(f"{n} ({r.joints} joints, {r.actions} actions)"
                                            for n, r in list(t.robots.items())[:8]))
    lines.append("modules:")
    for name, fs in t.families.items():
        ins = ", ".join(f"{n}" for n in fs.input_names)
        lines.append(f"  {name}({ins}) -> {fs.family.decl.output}: {fs.out.describe(_vals(c, fs.out.dov))}")
    return "\n".join(lines)


def _vals(c: Compilation, dov: str | None) -> tuple[str, ...] | None:
    if dov is None:
        return None
    info = c.need_worlds().dov(dov)
    return info.values if info else None

