"""Guards, recovery and rendering: diagnostics as a product.

Absurd input gives a diagnostic, never a RecursionError or a hang, through
`compodsl.parse` and through `compodsl check`; a file's syntax errors all
come in one run, in order; diagnostics render with the source line, a caret,
the import chain and the hint, pickle, and print as the JSON DESIGN.md names.
"""

from __future__ import annotations

import json
import pickle
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

import compodsl
from compodsl.cli import app
from compodsl.errors import CompoError, Diagnostic, SourceMap, SyntaxCompoError
from compodsl.parser import MAX_EXPR_OPERATORS, MAX_FILE_BYTES, MAX_NESTING, parse_source
from compodsl.spans import Span
from compodsl.syntax_errors import MAX_SYNTAX_ERRORS

CASES = Path(__file__).resolve().parent / "cases"
HUGE = {
    "sum of 10,000 terms": ("compodsl 1\nlet a = " + " + ".join(["1"] * 10_000) + "\n", "E053"),
    "5,000 nested minus signs": ("compodsl 1\nlet a = " + "- " * 5_000 + "1\n", "E053"),
    "5,000 nested parentheses": ("compodsl 1\nlet a = " + "(" * 5_000 + "1" + ")" * 5_000 + "\n", "E051"),
    "5,000 nested lists": ("compodsl 1\nlet a = " + "[" * 5_000 + "]" * 5_000 + "\n", "E051"),
    "products and calls in a chain": ("compodsl 1\nlet a = " + " * ".join(["f(k = 1)"] * 3_000) + "\n", "E053"),
    "unclosed parentheses": ("compodsl 1\nlet a = " + "(" * 5_000 + "\n", "E051"),
    "3,000 lets naming the next": ("compodsl 1\n" + "".join(f"let a{i} = a{i + 1}\n" for i in range(3_000))
                                   + "let a3000 = 1\nelement e = block(size = a0)\n", "E054"),
    "lets naming each other": ("compodsl 1\nlet a = b\nlet b = a\nelement e = block(size = a)\n", "E114"),
}


def codes(text: str) -> list[str]:
    try:
        compodsl.parse(text, "huge.compo")
    except CompoError as e:
        return [d.code for d in e.diagnostics]
    return []


@pytest.mark.parametrize("text,code", HUGE.values(), ids=list(HUGE))
def test_absurd_input_is_a_diagnostic_through_parse(text: str, code: str) -> None:
    start = time.perf_counter()
    assert code in codes(text)  # a RecursionError would escape and fail the test
    assert time.perf_counter() - start < 5


@pytest.mark.parametrize("text,code", HUGE.values(), ids=list(HUGE))
def test_absurd_input_is_a_diagnostic_through_check(text: str, code: str, tmp_path: Path) -> None:
    path = tmp_path / "huge.compo"
    path.write_text(text, encoding="utf-8")
    result = CliRunner().invoke(app, ["check", str(path)])
    assert result.exit_code == 1, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    assert f"error[{code}]" in result.output


def test_limits_leave_room_for_real_specs() -> None:
    """Just under every limit still parses and resolves."""
    deep = "(" * (MAX_NESTING - 1) + " + ".join(["1"] * MAX_EXPR_OPERATORS) + ")" * (MAX_NESTING - 1)
    spec = compodsl.parse(f"compodsl 1\nlet a = {deep}\nlet b = {'- ' * (MAX_EXPR_OPERATORS - 1)}1\n", "x.compo")
    assert [d.name for d in spec.decls] == ["a", "b"]


def test_file_size_guard() -> None:
    text = "compodsl 1\n" + "# padding\n" * (MAX_FILE_BYTES // 10 + 1)
    with pytest.raises(SyntaxCompoError) as e:
        parse_source(text, "big.compo")
    assert [d.code for d in e.value.diagnostics] == ["E050"]


def test_a_garbage_file_stops_after_enough_errors_in_linear_time() -> None:
    text = "compodsl 1\n" + "x: = ) 1\n" * 50_000 + "let a = " + "1 ) " * 50_000
    start = time.perf_counter()
    with pytest.raises(SyntaxCompoError) as e:
        parse_source(text, "garbage.compo")
    assert time.perf_counter() - start < 10
    assert len(e.value.diagnostics) == MAX_SYNTAX_ERRORS + 1 and e.value.diagnostics[-1].code == "E055"


def test_every_syntax_error_in_one_run_sorted() -> None:
    text = (CASES / "syntax_many_errors.compo").read_text(encoding="utf-8")
    with pytest.raises(SyntaxCompoError) as e:
        parse_source(text, "many.compo")
    diags = e.value.diagnostics
    assert len(diags) >= 9
    positions = [(d.span.line, d.span.column) for d in diags if d.span]
    assert positions == sorted(positions) and len(set(positions)) == len(positions)


def test_recovery_keeps_checking_after_an_unclosed_block() -> None:
    text = "compodsl 1\nscene s {\n  gravity = 0\n\nlet a: 1\nlet b = [1, 2)\n"
    with pytest.raises(SyntaxCompoError) as e:
        parse_source(text, "x.compo")
    assert [(d.code, d.span.line) for d in e.value.diagnostics if d.span] == \
        [("E015", 2), ("E011", 5), ("E026", 6)]


def test_render_has_source_line_caret_chain_and_hint() -> None:
    sources = SourceMap()
    sources.add("lib.compo", "compodsl 1\nelement red = block(sise = 0.2)\n")
    d = Diagnostic("E202", "unknown parameter `sise` for `block`", Span("lib.compo", 2, 21, 2, 31),
                   "did you mean `size`?", chain=(Span("main.compo", 3, 1, 3, 20), Span("all.compo", 2, 1, 2, 9)))
    assert d.render(sources).splitlines() == [
        "lib.compo:2:21: error[E202]: unknown parameter `sise` for `block`",
        "   2 | element red = block(sise = 0.2)",
        "                           ^^^^^^^^^^",
        "  imported from all.compo:2:1",
        "  imported from main.compo:3:1",
        "  hint: did you mean `size`?",
    ]


def test_render_aligns_the_caret_under_tabs_and_clamps_wide_spans() -> None:
    sources = SourceMap()
    sources.add("t.compo", "compodsl 1\n\tlet a = 3 @ 4\n")
    d = Diagnostic("E002", "unexpected character `@`", Span("t.compo", 2, 12, 2, 40))
    line, caret = d.render(sources).splitlines()[1:3]
    assert caret.index("^") == line.index("@") and caret.count("^") == len(line) - line.index("@")


def test_source_lines_are_counted_like_the_lexer() -> None:
    """Only "\\n" ends a line: a form feed must not shift the line shown."""
    sources = SourceMap()
    sources.add("f.compo", "compodsl 1\x0c\nlet a = 1 @\n")
    assert sources.line(Span("f.compo", 2, 11, 2, 12)) == "let a = 1 @"


def test_a_byte_order_mark_is_not_an_error() -> None:
    spec = compodsl.parse("\ufeffcompodsl 1\nlet a = 1\n", "bom.compo")
    assert [d.name for d in spec.decls] == ["a"]


def test_diagnostics_and_errors_pickle() -> None:
    with pytest.raises(SyntaxCompoError) as e:
        parse_source("compodsl 1\nlet a: 1\nlet b = 2;\n", "p.compo")
    again = pickle.loads(pickle.dumps(e.value))
    assert type(again) is SyntaxCompoError and again.diagnostics == e.value.diagnostics
    assert str(again) == str(e.value)


def test_cli_exit_codes_and_json_keys(tmp_path: Path) -> None:
    good, bad = tmp_path / "good.compo", tmp_path / "bad.compo"
    good.write_text("compodsl 1\nlet a = 1\n", encoding="utf-8")
    bad.write_text("compodsl 1\nlet a: 1\nelement e = block(sise = 1)\n", encoding="utf-8")
    runner = CliRunner()
    assert runner.invoke(app, ["check", str(good)]).exit_code == 0
    text = runner.invoke(app, ["check", str(bad)])
    assert text.exit_code == 1 and "bad.compo:2:6: error[E011]" in text.output and "^" in text.output
    out = runner.invoke(app, ["check", "--format", "json", str(bad)])
    assert out.exit_code == 1
    items = json.loads(out.stdout)
    assert [i["code"] for i in items] == ["E011"]  # a file with syntax errors is not resolved
    assert set(items[0]) == {"file", "line", "column", "end_line", "end_column", "severity", "code", "message", "hint"}
    assert runner.invoke(app, ["check", str(tmp_path / "missing.compo")]).exit_code == 2
    assert runner.invoke(app, ["check", "--format", "yaml", str(good)]).exit_code == 2


def test_labelled_examples_fail_where_their_mistake_is() -> None:
    """An example whose first error is elsewhere would teach a wrong signature."""
    from compodsl.parser import lark_parser
    from compodsl.syntax_errors import MISTAKES, example_errors

    wrong = [(m.code, example, str(tok)) for m, example, _, tok in example_errors(lark_parser())
             if tok is None or not m.fails_at(tok)]
    assert not wrong
    assert all(m.examples for m in MISTAKES if m.code != "E013")  # E013 is told by its words


def test_cli_shows_the_import_chain_of_an_error_in_a_library(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(CASES / "import_error_in_library")
    result = CliRunner().invoke(app, ["check", "main.compo"])
    assert result.exit_code == 1
    lines = result.stdout.splitlines()
    assert lines[0] == "lib/arms.compo:2:50: error[E202]: unknown parameter `torque` for `planar_arm`"
    assert lines[3:6] == ["  imported from lib/all.compo:2:1", "  imported from main.compo:2:1",
                          "  hint: did you mean `torque_limit`?"]


def test_checking_every_golden_case_at_once_never_crashes() -> None:
    result = CliRunner().invoke(app, ["check", str(CASES)])
    assert result.exit_code == 1
    assert result.exception is None or isinstance(result.exception, SystemExit)
    assert "internal error" not in result.output and "Traceback" not in result.output
