"""Fuzzing the front end with broken versions of the shipped specs.

Every variant of a `specs/**/*.compo` file — tokens deleted, duplicated or
swapped, random characters and keywords inserted, the text truncated — must
either parse and resolve, or raise `CompoError` whose diagnostics all have
valid spans. Any other exception (a crash in the parser, the recovery, the
AST builder or the resolver) fails the test. Two hundred variants also go
through `compodsl check` in-process: exit code 1, no traceback.

Hypothesis runs derandomized, so CI sees the same variants every run.
"""

from __future__ import annotations

import re
import shutil
from functools import cache, lru_cache
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from compodsl import ast, ir
from compodsl.cli import app
from compodsl.errors import CompoError
from compodsl.parser import lark_parser, parse_source
from compodsl.resolve import Loader, import_alias, resolve_source
from compodsl.syntax_errors import keyword_types

ROOT = Path(__file__).resolve().parent.parent
SPECS = sorted((ROOT / "specs").rglob("*.compo"))
# Lexemes: strings (closed or not), words, numbers, comments, punctuation, runs of blanks.
LEXEME = re.compile(r'"(?:[^"\\\n]|\\.)*"?|[A-Za-z_][A-Za-z0-9_]*|[0-9][0-9.x]*|#[^\n]*|->|\.\.|\s+|.', re.S)
ODD_CHARACTERS = list("@$%^&!?;'`\\|<>\"{}[](),.:=*/+-~#\t\f\v\r\n") + ["\x00", "\u2028", "é", "∑", "\ufeff"]
def fuzz(examples: int) -> settings:
    return settings(max_examples=examples, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])


@cache
def spec_text(i: int) -> str:
    return SPECS[i].read_text(encoding="utf-8")


@cache
def lexemes(i: int) -> tuple[str, ...]:
    return tuple(LEXEME.findall(spec_text(i)))


@cache
def libraries(i: int) -> dict[str, ir.Spec]:
    """The loaded imports of the original spec, so variants resolve against them."""
    loader = Loader()
    spec = loader.load(SPECS[i])
    assert spec is not None, loader.diagnostics
    return dict(spec.library)


@lru_cache(maxsize=1)
def keywords() -> list[str]:
    return sorted(keyword_types(lark_parser()))


def position(draw: st.DrawFn, size: int) -> int:
    """An index in range(size), spread over the whole text: hypothesis favours
    small integers, which would keep every mutation near the header."""
    return draw(st.integers(0, 2**32)) % max(1, size)


@st.composite
def mutated(draw: st.DrawFn) -> tuple[int, str]:
    i = draw(st.integers(0, len(SPECS) - 1))
    toks = list(lexemes(i))
    for _ in range(draw(st.integers(1, 4))):
        if not toks:
            break
        op = draw(st.sampled_from(["delete", "duplicate", "swap", "character", "keyword", "punctuation"]))
        k = position(draw, len(toks))
        if op == "delete":
            del toks[k]
        elif op == "duplicate":
            toks.insert(k, toks[k])
        elif op == "swap":
            j = position(draw, len(toks))
            toks[k], toks[j] = toks[j], toks[k]
        elif op == "character":
            toks.insert(k, draw(st.sampled_from(ODD_CHARACTERS)))
        elif op == "keyword":
            toks.insert(k, " " + draw(st.sampled_from(keywords())) + " ")
        else:
            toks.insert(k, draw(st.sampled_from(["{", "}", "(", ")", "[", "]", ",", "=", "->", "/", "-", "*", ":"])))
    return i, "".join(toks)


@st.composite
def truncated(draw: st.DrawFn) -> tuple[int, str]:
    i = draw(st.integers(0, len(SPECS) - 1))
    text = spec_text(i)
    return i, text[:position(draw, len(text) + 1)]


def check_variant(i: int, text: str) -> None:
    """Parse and resolve; only CompoError with valid spans may come out."""
    name = f"{SPECS[i].stem}.compo"
    try:
        src = parse_source(text, name)
        resolve_source(src, library=_libraries_for(i, src))
    except CompoError as e:
        assert e.diagnostics, "CompoError without diagnostics"
        lines = text.count("\n") + 1
        for d in e.diagnostics:
            assert d.code.startswith("E") and d.message, d
            s = d.span
            assert s is not None, f"no span: {d}"
            assert s.file == name, d
            assert 1 <= s.line <= lines and s.column >= 1, (d, lines)
            assert (s.end_line, s.end_column) >= (s.line, s.column), d
            assert d.render(), d


def _libraries_for(i: int, src: ast.SourceFile) -> dict[str, ir.Spec]:
    libs = libraries(i)
    wanted = {d.alias or import_alias(d.path) for d in src.decls if isinstance(d, ast.Import)}
    return {alias: spec for alias, spec in libs.items() if alias in wanted}


def test_the_shipped_specs_are_valid() -> None:
    assert len(SPECS) >= 5
    for i in range(len(SPECS)):
        check_variant(i, spec_text(i))


@fuzz(1500)
@given(mutated())
def test_mutated_specs_give_diagnostics_not_crashes(variant: tuple[int, str]) -> None:
    check_variant(*variant)


@fuzz(600)
@given(truncated())
def test_truncated_specs_give_diagnostics_not_crashes(variant: tuple[int, str]) -> None:
    check_variant(*variant)


@pytest.fixture(scope="module")
def spec_tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of specs/, so variants written there find their imports."""
    root = tmp_path_factory.mktemp("fuzz") / "specs"
    shutil.copytree(ROOT / "specs", root)
    return root


def _broken(i: int, text: str) -> bool:
    try:
        parse_source(text, "x.compo")
    except CompoError:
        return True
    return False


@fuzz(200)
@given(st.one_of(mutated(), truncated()))
def test_cli_check_reports_broken_variants_without_traceback(spec_tree: Path, variant: tuple[int, str]) -> None:
    i, text = variant
    original = SPECS[i].relative_to(ROOT / "specs")
    target = spec_tree / original.parent / "fuzz_variant.compo"
    target.write_text(text, encoding="utf-8")
    result = CliRunner().invoke(app, ["check", str(target)])
    output = result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), output
    assert "Traceback" not in output and "internal error" not in output
    assert result.exit_code in (0, 1), output
    if _broken(i, text):
        assert result.exit_code == 1, output
        assert "fuzz_variant.compo:" in output and "error[E" in output
