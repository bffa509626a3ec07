"""`ir.calls` finds every call in an expression, the one walk capability
checks and embedding lookups share."""

from __future__ import annotations

from compodsl import ir


def test_calls_reach_arguments_keywords_operands_and_lists() -> None:
    # 0.5 * -f(g(1), k = [h(2)]) + m()
    f = ir.Call(fn="f", args=(ir.Call(fn="g", args=(ir.Number(value=1),)),),
                kwargs=(ir.KwArg(name="k", value=ir.List(items=(ir.Call(fn="h", args=(ir.Number(value=2),)),))),))
    value = ir.BinOp(op="+", left=ir.BinOp(op="*", left=ir.Number(value=0.5), right=ir.Neg(operand=f)),
                     right=ir.Call(fn="m"))
    assert [c.fn for c in ir.calls(value)] == ["f", "g", "h", "m"]


def test_no_calls_in_plain_values() -> None:
    assert list(ir.calls(ir.List(items=(ir.Number(value=1), ir.Ref(target="a"))))) == []
