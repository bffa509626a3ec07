"""docs/errors.md is right and complete.

Every `### E###` entry's wrong example is run and must give its code; its
fix, when it is code, must not. Every code the source raises must have an
entry, so a new code cannot ship undocumented.
"""

from __future__ import annotations

import json
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

import compodsl
from compodsl.cli import app
from compodsl.errors import CompoError, CompoWarning, SourceMap
from compodsl.resolve import Loader

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "errors.md"
ENTRY = re.compile(r"^### ([EW]\d{3}) (.+)$", re.M)
BLOCK = re.compile(r"^(Wrong|Fix):\n```([^\n]*)\n(.*?)^```$", re.M | re.S)
CODE_IN_SOURCE = re.compile(r"\"([EW]\d{3})\"")
FILE_MARK = re.compile(r"^# --- file: (\S+)\n", re.M)
RUNNABLE = ("compo", "compo compile", "compo check", "json")


@dataclass(frozen=True)
class Example:
    code: str
    role: str  # "Wrong" or "Fix"
    runner: str  # the fence's info string
    text: str


def entries() -> dict[str, str]:
    text = DOC.read_text(encoding="utf-8")
    heads = list(ENTRY.finditer(text))
    return {m.group(1): text[m.end():heads[i + 1].start() if i + 1 < len(heads) else len(text)]
            for i, m in enumerate(heads)}


def examples() -> list[Example]:
    return [Example(code, m.group(1), m.group(2).strip(), m.group(3))
            for code, body in entries().items() for m in BLOCK.finditer(body)]


def codes_in_source() -> set[str]:
    files = [*(ROOT / "compodsl").rglob("*.py"), *(ROOT / "backends").rglob("*.py")]
    return {c for f in files for c in CODE_IN_SOURCE.findall(f.read_text(encoding="utf-8"))}


def write_files(example: Example, folder: Path) -> Path:
    """The example's files (split at `# --- file: NAME`); the first is the main one."""
    (folder / "compodsl.toml").write_text("# example project\n", encoding="utf-8")
    parts = FILE_MARK.split(example.text)
    main = folder / ("main.json" if example.runner == "json" else "main.compo")
    main.write_text(parts[0], encoding="utf-8")
    for name, body in zip(parts[1::2], parts[2::2], strict=True):
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(body, encoding="utf-8")
    return main


def codes_of(example: Example, folder: Path, monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The codes, warnings too, that loading reports (then, for `compo compile`, the passes;
    for `compo check`, the whole `compodsl check` command)."""
    main = write_files(example, folder)
    monkeypatch.chdir(folder)
    monkeypatch.delenv("COMPODSL_PATH", raising=False)
    if example.runner == "compo check":  # the whole command, the run plan's checks included
        result = CliRunner().invoke(app, ["check", str(main), "--format", "json"])
        return [d["code"] for d in json.loads(result.stdout)]
    loader = Loader(lib_paths=[], sources=SourceMap())
    spec = loader.load(main)
    codes = [d.code for d in loader.diagnostics]
    if example.runner != "compo compile" or codes:
        return codes
    assert spec is not None
    try:
        with warnings.catch_warnings():  # read from the compilation below, not issued
            warnings.simplefilter("ignore", CompoWarning)
            program = compodsl.compile(spec)
    except CompoError as e:
        return [d.code for d in e.diagnostics]
    return [d.code for d in program.compilation.warnings]


def _id(e: Example) -> str:
    return f"{e.code}-{e.role.lower()}"


@pytest.mark.parametrize("example", [e for e in examples() if e.runner in RUNNABLE], ids=_id)
def test_documented_example(example: Example, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    codes = codes_of(example, tmp_path, monkeypatch)
    if example.role == "Wrong":
        assert example.code in codes, f"{example.code}'s wrong example gives {codes}"
    else:
        assert codes == [], f"{example.code}'s fix still gives {codes}"


def test_every_entry_has_a_wrong_example_and_a_fix() -> None:
    for code, body in entries().items():
        blocks = {m.group(1) for m in BLOCK.finditer(body)}
        assert "Wrong" in blocks, f"{code} has no wrong example"
        assert "Fix" in blocks or "\nFix:" in body, f"{code} has no fix"


def test_syntax_name_and_parameter_codes_are_all_run() -> None:
    """The check-stage codes must have runnable examples (E050/E052/E054/E055
    need huge inputs and are run in test_guards.py and the golden cases)."""
    by_code = {e.code: e.runner for e in examples() if e.role == "Wrong"}
    check_stage = [c for c in by_code if c[1] in "012" and c not in ("E050", "E052", "E054", "E055")]
    assert check_stage and all(by_code[c] in RUNNABLE for c in check_stage), \
        [c for c in check_stage if by_code[c] not in RUNNABLE]


def test_every_code_in_the_source_is_documented() -> None:
    missing = sorted(codes_in_source() - set(entries()))
    assert not missing, f"codes raised in the source but missing from docs/errors.md: {missing}"


def test_every_documented_code_exists() -> None:
    stale = sorted(set(entries()) - codes_in_source())
    assert not stale, f"docs/errors.md documents codes nothing raises: {stale}"
