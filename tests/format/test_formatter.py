"""The formatter: canonical layout, comments kept, idempotent, IR-preserving."""

from __future__ import annotations

from pathlib import Path

import pytest

import compodsl
from compodsl import ir
from compodsl.formatter import format_spec, format_text, number_text, string_text
from compodsl.parser import parse_source

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted((ROOT / "specs").rglob("*.compo"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(ROOT)))
def test_shipped_specs_are_idempotent_and_round_trip(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    once = format_text(text, str(path))
    assert format_text(once, str(path)) == once
    assert compodsl.parse(once, str(path)) == compodsl.parse(text, str(path))
    assert [c.text for c in parse_source(once).comments] == [c.text for c in parse_source(text).comments]
    spec = compodsl.parse(text, str(path))
    assert compodsl.parse(format_spec(spec), str(path)) == spec


MESSY = """# file comment
compodsl   1   # version

import "lib/arms.compo"   as arms
let   x=1.50   # kept as written
let y = 007 + 1E5 * -( 2.5e+04 - 3 )
dov robot {   arms.arm3 arms.arm4   }
dov task {
  # own-line comment before a value
  red = reach(target = blk)   # trailing comment
  green = reach(target = blk)


  # dangling at the end of the block
}
element blk = block(size = 0.2, color = [1, 0, 0], place = uniform(x = [-1, 1], y = [-1, 1]), free = true)
arch head(z) {
  concat z -> dense 80   # first line
  -> relu -> dense 80 -> relu -> action
}
train { budget quick { demos = 2   epochs = 5 } }
# end of file
"""

CANONICAL = """# file comment
compodsl 1  # version

import "lib/arms.compo" as arms
let x = 1.50  # kept as written
let y = 7 + 1e5 * -(2.5e4 - 3)
dov robot { arms.arm3 arms.arm4 }
dov task {
  # own-line comment before a value
  red = reach(target = blk)  # trailing comment
  green = reach(target = blk)

  # dangling at the end of the block
}
element blk = block(
  size = 0.2,
  color = [1, 0, 0],
  place = uniform(x = [-1, 1], y = [-1, 1]),
  free = true,
)
arch head(z) {
  concat z -> dense 80  # first line
  -> relu -> dense 80 -> relu -> action
}
train { budget quick { demos = 2 epochs = 5 } }
# end of file
"""


def test_canonical_layout_and_comment_placement() -> None:
    assert format_text(MESSY) == CANONICAL
    assert format_text(CANONICAL) == CANONICAL
    assert compodsl.parse(CANONICAL) == compodsl.parse(MESSY)


def test_comments_inside_calls_and_lists_stay_inside() -> None:
    text = """compodsl 1
let colors = [  # the palette
  1, 2,  # first two
  # then
  3,
]
let c = rgba(1, 0,  # green off
  0, 1)
"""
    out = format_text(text)
    assert out == """compodsl 1

let colors = [  # the palette
  1,
  2,  # first two
  # then
  3,
]
let c = rgba(
  1,
  0,  # green off
  0,
  1,
)
"""
    assert format_text(out) == out


def test_long_pipeline_fills_lines_and_breaks_before_arrow() -> None:
    layers = " -> ".join(["dense 80", "relu"] * 12)
    out = format_text(f"compodsl 1\nmodule m[d](obs.ee) -> action {{ {layers} }}\n")
    lines = out.splitlines()
    assert lines[2] == "module m[d](obs.ee) -> action {"
    body = lines[3:-1]
    assert body[0].startswith("  dense 80 -> relu")
    assert all(line.startswith("  -> ") for line in body[1:])
    assert all(len(line) <= 100 for line in lines)
    assert format_text(out) == out


def test_short_blocks_stay_on_one_line_where_written_so() -> None:
    one = "compodsl 1\n\nobservation o { extrinsic ee = fingertip_position() }\n"
    assert format_text(one) == one
    many = "compodsl 1\n\nobservation o {\n  extrinsic ee = fingertip_position()\n}\n"
    assert format_text(many) == many


@pytest.mark.parametrize(("text", "canonical"), [
    ("0", "0"), ("007", "7"), ("1.50", "1.50"), ("00.5", "0.5"), ("1E5", "1e5"),
    ("2.5e+04", "2.5e4"), ("3e-007", "3e-7"), ("1e0", "1e0"),
])
def test_number_text_is_canonical_and_keeps_the_value(text: str, canonical: str) -> None:
    assert number_text(text) == canonical
    value = int(text) if text.isdigit() else float(text)
    assert (int(canonical) if canonical.isdigit() else float(canonical)) == value
    assert type(int(canonical) if canonical.isdigit() else float(canonical)) is type(value)


@pytest.mark.parametrize("value", ["plain", 'say "hi"', "back\\slash", "tab\tnew\nline", "é ü 中", "é\\n", "\x01"])
def test_strings_re_escape_to_the_same_value(value: str) -> None:
    spec = compodsl.parse(f"compodsl 1\nlet s = {string_text(value)}\n")
    assert spec.decls[0].value == ir.String(value=value)


def test_floats_never_lose_precision() -> None:
    for v in (0.1, 1 / 3, 1e-300, 123456789.123456789, 2.0**-1074, 1e22):
        spec = ir.Spec(decls=(ir.Let(name="x", value=ir.Number(value=v)),))
        back = compodsl.parse(compodsl.format(spec))
        assert back.decls[0].value.value == v  # type: ignore[union-attr]
        assert isinstance(back.decls[0].value.value, float)  # type: ignore[union-attr]


def test_python_built_ir_prints_and_reads_back_equal() -> None:
    spec = ir.Spec(decls=(
        ir.Import(path="lib/arms.compo", alias="arms"),
        ir.Element(role="element", name="blk", value=ir.Call(fn="block", kwargs=(
            ir.KwArg(name="size", value=ir.Number(value=0.2)),))),
        ir.Dov(name="robot", values=(
            ir.DovValue(name="arm3", value=ir.Ref(target="arms.arm3")),
            ir.DovValue(name="big", value=ir.Ref(target="arms.arm4")),
        )),
        ir.Dov(name="task", values=(ir.DovValue(name="red", value=ir.Call(fn="reach", args=(ir.Ref(target="blk"),))),)),
        ir.Let(name="k", value=ir.BinOp(op="*", left=ir.Number(value=-2),
                                        right=ir.BinOp(op="-", left=ir.Number(value=1), right=ir.Number(value=3)))),
        ir.Arch(name="head", params=("z",), pipeline=ir.Pipeline(layers=(
            ir.Layer(name="dense", args=(ir.Number(value=80),)), ir.Layer(name="action")))),
        ir.Module(name="robot", dov=ir.Ref(target="robot"), inputs=(ir.Ref(target="obs", attrs=("ee",)),),
                  output="action", arch=ir.Ref(target="head")),
        ir.Train(budgets=(ir.Budget(name="quick", settings=(ir.Setting(name="epochs", value=ir.Number(value=5)),)),)),
    ))
    text = compodsl.format(spec)
    assert "dov robot {\n  arms.arm3\n  big = arms.arm4\n}" in text
    assert "dov task { red = reach(blk) }" in text
    assert "let k = -2 * (1 - 3)" in text
    assert compodsl.parse(text) == spec


def test_negative_numbers_read_back_as_numbers() -> None:
    """`-1` resolves to the number -1 (not a negation of 1), so a negative
    `ir.Number` built in Python reads back equal; a negated name stays a negation."""
    spec = ir.Spec(decls=(ir.Let(name="a", value=ir.Number(value=-1)), ir.Let(name="b", value=ir.Number(value=-0.5)),
                          ir.Let(name="c", value=ir.Neg(operand=ir.Ref(target="a")))))
    text = compodsl.format(spec)
    assert "let a = -1" in text and "let c = -a" in text
    assert compodsl.parse(text) == spec


def test_spec_that_the_language_cannot_write_is_refused() -> None:
    spec = ir.Spec(decls=(ir.Let(name="r", value=ir.Range(lo=-1, hi=2)),))
    with pytest.raises(ValueError, match="/decls/0/value/lo"):
        compodsl.format(spec)
    with pytest.raises(ValueError, match="not a name"):
        compodsl.format(ir.Spec(decls=(ir.Let(name="two words", value=ir.Number(value=1)),)))
