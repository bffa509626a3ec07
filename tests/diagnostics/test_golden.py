"""Golden diagnostics: each wrong spec under `cases/` gives exactly the listed diagnostics.

A case is a `cases/NAME.compo` with `cases/NAME.expected`, or a folder
`cases/NAME/` holding `main.compo` (and the files it imports) with
`cases/NAME/expected`. Each expected line is `CODE LINE COLUMN MESSAGE`;
a diagnostic in another file than the case's main file is written
`CODE FILE:LINE COLUMN MESSAGE`, its path relative to the case's folder.
A diagnostic's hint, when it has one, follows on its own line as
`    hint: HINT`, so suggestions ("did you mean") are pinned too.
Regenerate after a deliberate wording change with
`COMPODSL_UPDATE_GOLDEN=1 python -m pytest tests/diagnostics` and review the diff.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from compodsl.errors import Diagnostic, SourceMap
from compodsl.resolve import Loader

CASES = Path(__file__).resolve().parent / "cases"
UPDATE = os.environ.get("COMPODSL_UPDATE_GOLDEN") == "1"


def case_mains() -> list[Path]:
    singles = sorted(CASES.glob("*.compo"))
    folders = sorted(p / "main.compo" for p in CASES.iterdir() if (p / "main.compo").is_file())
    return singles + folders


def expected_path(main: Path) -> Path:
    return main.parent / "expected" if main.name == "main.compo" else main.with_suffix(".expected")


def case_name(main: Path) -> str:
    return main.parent.name if main.name == "main.compo" else main.stem


def diagnostics_of(main: Path, monkeypatch: pytest.MonkeyPatch) -> list[Diagnostic]:
    """What `compodsl check` reports for the case, paths relative to its folder."""
    monkeypatch.chdir(main.parent)
    monkeypatch.delenv("COMPODSL_PATH", raising=False)
    loader = Loader(lib_paths=[], sources=SourceMap())
    loader.load(Path(main.name))
    return loader.diagnostics


def lines_of(d: Diagnostic, main: Path) -> list[str]:
    assert d.span is not None, f"diagnostic without a span: {d}"
    where = f"{d.span.line}" if d.span.file == main.name else f"{d.span.file}:{d.span.line}"
    out = [f"{d.code} {where} {d.span.column} {d.message}"]
    if d.hint:
        out.append(f"    hint: {d.hint}")
    return out


@pytest.mark.parametrize("main", case_mains(), ids=case_name)
def test_golden_diagnostics(main: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    diagnostics = diagnostics_of(main, monkeypatch)
    assert len(set(diagnostics)) == len(diagnostics), "a diagnostic is reported twice"
    got = [line for d in diagnostics for line in lines_of(d, main)]
    path = expected_path(main)
    if UPDATE:
        path.write_text("".join(g + "\n" for g in got), encoding="utf-8")
    want = path.read_text(encoding="utf-8").splitlines()
    assert got == want


def test_there_are_enough_cases() -> None:
    mains = case_mains()
    assert len(mains) >= 40
    syntax = [m for m in mains if case_name(m).startswith("syntax_")]
    assert len(syntax) >= 15 and len(mains) - len(syntax) >= 20


def test_every_case_expects_a_diagnostic() -> None:
    for main in case_mains():
        first = expected_path(main).read_text(encoding="utf-8").split(" ", 1)[0]
        assert first[:1] in ("E", "W"), f"{case_name(main)} expects no diagnostic"
