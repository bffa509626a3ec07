"""`Node.make` (the resolver's fast constructor) builds the same nodes as validation."""

from pathlib import Path

import compodsl
from compodsl import ir

SPEC = Path(__file__).resolve().parents[2] / "specs" / "modular" / "reach_colors.compo"


def test_made_and_validated_specs_agree() -> None:
    made = compodsl.load(SPEC)
    validated = ir.Spec.model_validate(made.model_dump())
    assert made == validated
    for a, b in zip(made.decls, validated.decls, strict=True):
        assert hash(a) == hash(b)
        assert a.model_dump() == b.model_dump()
        assert a.model_fields_set <= set(type(a).model_fields)


def test_defaults_fill_missing_fields() -> None:
    node = ir.Call.make(fn="rgba")
    assert node.args == () and node.kwargs == () and node.declared is False and node.kind == "call"
    assert node == ir.Call(fn="rgba")
