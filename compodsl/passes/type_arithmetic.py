"""Pass 6, typing of embedding arithmetic and attention slots.

Takes the shape table, returns `ExprTypes`: the shape of both sides of every
constraint (`phi_s(pre) - phi_s(post) ~ phi_o(o)`: operands of `+`/`-` and the
two sides of `~` have equal widths; `dot` and `cosine` give scalars) and of
every attention slot (its weight matrix W is K x D, D the width of the
features it attends over). Module inputs written as expressions were typed by
shape inference with the same rules.
"""

from __future__ import annotations

from dataclasses import dataclass

from compodsl import ir
from compodsl.errors import CompileError
from compodsl.evaluate import py_value, setting
from compodsl.passes.build_dags import expr_text
from compodsl.passes.infer_shapes import ShapeInference
from compodsl.passes.layer_shapes import Shape, ShapeMismatch, fmt
from compodsl.passes.state import Compilation


@dataclass(frozen=True)
class ConstraintType:
    name: str
    lhs: Shape
    rhs: Shape


@dataclass(frozen=True)
class SlotType:
    name: str
    slots: int
    width: int


@dataclass(frozen=True)
class ExprTypes:
    constraints: tuple[ConstraintType, ...]
    slots: tuple[SlotType, ...]
    lets: dict[str, Shape]  # `let`s that compute on embeddings (heatmaps, similarities)


def _scalar(s: Shape) -> str:
    return fmt(s) if s else "a scalar"


def type_arithmetic(c: Compilation) -> Compilation:
    table = c.need_shapes()
    inf = ShapeInference(c, table)
    constraints = []
    for k in c.spec.of_kind(ir.Constraint):
        try:
            lhs, rhs = inf.expr_fact(k.lhs), inf.expr_fact(k.rhs)
            if lhs == rhs and lhs.dov is not None:  # per-world sizes that agree (e.g. actions per robot)
                ls = rs = lhs.shapes[0]
            else:
                ls, rs = inf._const(lhs, k.lhs), inf._const(rhs, k.rhs)
        except ShapeMismatch as e:
            inf.sink.error("E340", f"constraint `{k.name}`: {e.message}", k.span, e.hint)
            continue
        if ls != rs:
            inf.sink.error("E341", f"constraint `{k.name}`: the left side `{expr_text(k.lhs)}` has {_scalar(ls)} but "
                           f"the right side `{expr_text(k.rhs)}` has {_scalar(rs)}", k.span,
                           "both sides of `~` must have the same width")
            continue
        constraints.append(ConstraintType(k.name, ls, rs))
    lets: dict[str, Shape] = {}
    for let in c.spec.of_kind(ir.Let):
        if not _computes(let.value):
            continue
        try:
            lets[let.name] = inf._const(inf.expr_fact(_inline(let.value, c.spec)), let.value)
        except ShapeMismatch as e:
            inf.sink.error("E344", f"`let {let.name}`: {e.message}", let.span, e.hint)
    slots = []
    for a in c.spec.of_kind(ir.Attention):
        t = _slot(a, c, inf)
        if t is not None:
            slots.append(t)
    inf.sink.raise_if_any(CompileError)
    return c.with_(types=ExprTypes(tuple(constraints), tuple(slots), lets))


def _computes(v: ir.Value) -> bool:
    """Does this value compute on embeddings (rather than being a plain constant)?"""
    if isinstance(v, ir.Call):
        return v.declared or v.fn in ("dot", "cosine", "argmax", "norm") or any(_computes(a) for a in v.args)
    if isinstance(v, ir.BinOp):
        return _computes(v.left) or _computes(v.right)
    return False


def _inline(v: ir.Value, spec: ir.Spec) -> ir.Value:
    """Replace references to other computing `let`s by their values."""
    if isinstance(v, ir.Ref) and not v.attrs:
        d = spec.lookup(v.target)
        if isinstance(d, ir.Let) and _computes(d.value):
            return _inline(d.value, spec)
        return v
    if isinstance(v, ir.Call):
        return v.model_copy(update={"args": tuple(_inline(a, spec) for a in v.args)})
    if isinstance(v, ir.BinOp):
        return v.model_copy(update={"left": _inline(v.left, spec), "right": _inline(v.right, spec)})
    return v


def _slot(a: ir.Attention, c: Compilation, inf: ShapeInference) -> SlotType | None:
    """W in R^{K x D} must match the feature width D of what the slot attends over."""
    k_set = setting(a.settings, "slots")
    k = int(py_value(k_set.value, c.spec)) if k_set is not None else 1
    feat = setting(a.settings, "features")
    width_set = setting(a.settings, "width") or setting(a.settings, "dim")
    width = int(py_value(width_set.value, c.spec)) if width_set is not None else None
    d: int | None = None
    if feat is not None:
        v = feat.value
        try:
            d = inf.feature_width(v)
        except ShapeMismatch as e:
            inf.sink.error("E342", f"attention `{a.name}` features: {e.message}", feat.span, e.hint)
            return None
    if width is not None and d is not None and width != d:
        assert feat is not None
        inf.sink.error("E343", f"attention `{a.name}`: W has width {width} but its features `{expr_text(feat.value)}` "
                       f"have width {d}", (width_set.span if width_set else None) or a.span,
                       f"set the slot width to {d}, or drop it and let the compiler infer it")
        return None
    return SlotType(a.name, k, width or d or 0)


def dump(c: Compilation) -> str:
    t = c.types
    assert t is not None
    lines = [f"{len(t.constraints)} constraint(s), {len(t.slots)} attention slot(s)"]
    lines += [f"  constraint {k.name}: {_scalar(k.lhs)} ~ {_scalar(k.rhs)}" for k in t.constraints]
    lines += [f"  attention {s.name}: W is {s.slots}x{s.width}" for s in t.slots]
    lines += [f"  let {n}: {_scalar(s)}" for n, s in t.lets.items()]
    return "\n".join(lines)
