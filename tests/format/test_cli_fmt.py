"""`compodsl fmt` (gofmt semantics) and `compodsl schema` from the command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from compodsl.cli import app
from compodsl.formatter import format_text

ROOT = Path(__file__).resolve().parents[2]
UGLY = "compodsl 1\nlet   x=1   # one\ndov d {a b}\n"
PRETTY = "compodsl 1\n\nlet x = 1  # one\ndov d { a b }\n"

runner = CliRunner()


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_prints_canonical_text_without_touching_the_file(tmp_path: Path) -> None:
    p = _write(tmp_path, "a.compo", UGLY)
    out = runner.invoke(app, ["fmt", str(p)])
    assert out.exit_code == 0, out.output
    assert out.stdout == PRETTY
    assert p.read_text() == UGLY


def test_check_lists_files_that_would_change_and_exits_1(tmp_path: Path) -> None:
    ugly = _write(tmp_path, "ugly.compo", UGLY)
    _write(tmp_path, "pretty.compo", PRETTY)
    out = runner.invoke(app, ["fmt", "--check", str(tmp_path)])
    assert out.exit_code == 1
    assert out.stdout.splitlines() == [str(ugly)]
    assert ugly.read_text() == UGLY
    ugly.write_text(PRETTY)
    assert runner.invoke(app, ["fmt", "--check", str(tmp_path)]).exit_code == 0


def test_write_rewrites_in_place(tmp_path: Path) -> None:
    p = _write(tmp_path, "a.compo", UGLY)
    for flag in ("--write", "-w"):
        out = runner.invoke(app, ["fmt", flag, str(p)])
        assert out.exit_code == 0, out.output
        assert p.read_text() == PRETTY
        assert out.stdout == ""


def test_syntax_errors_are_diagnostics_with_exit_1(tmp_path: Path) -> None:
    bad = _write(tmp_path, "bad.compo", "compodsl 1\nlet x = \n")
    good = _write(tmp_path, "good.compo", UGLY)
    out = runner.invoke(app, ["fmt", "-w", str(bad), str(good)])
    assert out.exit_code == 1
    assert "bad.compo:2:" in out.stderr and "error[E003]" in out.stderr
    assert bad.read_text() == "compodsl 1\nlet x = \n"
    assert good.read_text() == PRETTY  # the other files are still formatted


def test_usage_errors_exit_2(tmp_path: Path) -> None:
    assert runner.invoke(app, ["fmt", str(tmp_path / "missing.compo")]).exit_code == 2
    assert runner.invoke(app, ["fmt", str(tmp_path)]).exit_code == 2  # no .compo files
    p = _write(tmp_path, "a.compo", UGLY)
    assert runner.invoke(app, ["fmt", "--check", "--write", str(p)]).exit_code == 2


def test_undecodable_file_is_a_diagnostic_not_a_traceback(tmp_path: Path) -> None:
    p = tmp_path / "bin.compo"
    p.write_bytes(b"compodsl 1\n\xff\xfe\n")
    out = subprocess.run([sys.executable, "-m", "compodsl", "fmt", str(p)], capture_output=True, text=True)
    assert out.returncode == 1
    assert "Traceback" not in out.stderr
    assert "E103" in out.stderr


def test_shipped_specs_are_canonical() -> None:
    """`compodsl fmt --check specs/` passes (what the issue's "must show" asks)."""
    changed = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "specs").rglob("*.compo"))
               if format_text(p.read_text(encoding="utf-8"), str(p)) != p.read_text(encoding="utf-8")]
    assert changed == []


def test_schema_is_valid_json_describing_the_ir() -> None:
    out = runner.invoke(app, ["schema"])
    assert out.exit_code == 0
    schema = json.loads(out.stdout)
    assert schema["title"] == "Spec"
    defs = schema["$defs"]
    for name in ("Let", "Module", "Universe", "Tasks", "Train", "Call", "Ref"):
        assert name in defs
    assert "span" not in defs["Let"]["properties"]
    assert defs["Let"]["additionalProperties"] is False
