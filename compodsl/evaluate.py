"""Typed views of IR values for the stages after resolve.

The IR keeps calls as written (`block(size = 0.2, color = colors.red)`);
backends and the runtime want the validated parameter model of the kind
(`Block(size=0.2, color=(0, 0, 0, 1), ...)`). `params` gives it, following
`let`s and imports through the loaded spec.
"""

from __future__ import annotations

from typing import Any

from compodsl import ir, registry
from compodsl.errors import CompoError, Diagnostic
from compodsl.vocabulary.types import CallValue, DeclRef, PathRef


def py_value(v: Any, spec: ir.Spec) -> Any:
    """An IR value as the Python value parameter schemas validate."""
    if isinstance(v, (ir.Number, ir.String, ir.Bool)):
        return v.value
    if isinstance(v, ir.List):
        return [py_value(x, spec) for x in v.items]
    if isinstance(v, ir.Range):
        return (v.lo, v.hi)
    if isinstance(v, ir.Size):
        return (v.rows, v.cols)
    if isinstance(v, ir.Neg):
        x = py_value(v.operand, spec)
        return -x if isinstance(x, (int, float)) else PathRef("<expression>", v.span)
    if isinstance(v, ir.BinOp):
        from compodsl.resolve import fold_number

        folded = fold_number(v)
        return folded if folded is not None else PathRef("<expression>", v.span)
    if isinstance(v, ir.Ref):
        if v.attrs and (d := spec.lookup(v.target)) is not None and isinstance(d, ir.Dov):
            return DeclRef(v.text, "dov", None, v.span)
        if v.attrs:
            return PathRef(v.text, v.span)
        d = spec.lookup(v.target)
        if isinstance(d, ir.Let):
            owner = owner_of(spec, v.target)
            return py_value(d.value, owner)
        if d is not None:
            return DeclRef(v.target, d.kind, getattr(d, "role", None), v.span)
        k = registry.get(v.target)
        if k is not None:
            return CallValue(v.target, k.role, (), {}, v.span)
        return PathRef(v.text, v.span)
    if isinstance(v, ir.Call):
        k = registry.get(v.fn)
        args = tuple(py_value(a, spec) for a in v.args)
        kw = {a.name: py_value(a.value, spec) for a in v.kwargs}
        if k is not None and k.name in ("rgb", "rgba"):
            kw["_color"] = tuple(float(x) for x in args) + ((1.0,) if len(args) == 3 else ())
        return CallValue(v.fn, k.role if k else "declared", args, kw, v.span)
    raise TypeError(type(v))


def owner_of(spec: ir.Spec, path: str) -> ir.Spec:
    """The spec (file) that declares `path`, following import aliases."""
    head, _, rest = path.partition(".")
    if rest and head in spec.library:
        return owner_of(spec.library[head], rest)
    return spec


def params(call: ir.Call, spec: ir.Spec) -> registry.Params:
    """The validated parameter model of a call of a registered kind."""
    kind = registry.get(call.fn)
    if kind is None:
        raise CompoError(Diagnostic("E201", f"unknown kind `{call.fn}`", call.span))
    data = call_data(py_value(call, spec), kind)
    return kind.schema.model_validate(data)


def call_data(value: CallValue, kind: registry.Kind) -> dict[str, Any]:
    data = dict(zip(kind.positional, value.args))
    data.update({k: v for k, v in value.kwargs.items() if k != "_color"})
    return data


def nested_params(value: CallValue) -> registry.Params:
    """Params of a nested call value (e.g. the `place = uniform(...)` of a block)."""
    kind = registry.get(value.fn)
    if kind is None:
        raise KeyError(value.fn)
    return kind.schema.model_validate(call_data(value, kind))


def setting(settings: tuple[ir.Setting, ...], name: str) -> ir.Setting | None:
    for s in settings:
        if s.name == name:
            return s
    return None


def settings_model(block: str, settings: tuple[ir.Setting, ...], spec: ir.Spec) -> registry.Params:
    """A block's settings as its validated schema (`universe`, `train`, ...)."""
    kind = registry.get(f"{block}:settings")
    assert kind is not None, block
    return kind.schema.model_validate({s.name: py_value(s.value, spec) for s in settings})
