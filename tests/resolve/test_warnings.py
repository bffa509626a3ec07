"""Warnings (`W...` diagnostics) are reported but never stop a spec: `compodsl check`
prints them and exits 0, the Python API returns the spec and issues `CompoWarning`s."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import compodsl
from compodsl.errors import CompoWarning

SPEC = """compodsl 1
element puck = block(size = 0.1, free = true, damping = 2)
element slider = block(size = 0.1, free = true, rotate = false, damping = 2)
"""


@pytest.fixture
def spec_file(tmp_path: Path) -> Path:
    (tmp_path / "compodsl.toml").write_text("# project\n")
    path = tmp_path / "puck.compo"
    path.write_text(SPEC)
    return path


def test_load_returns_the_spec_and_warns(spec_file: Path) -> None:
    with pytest.warns(CompoWarning, match=r"W209.*`damping` of `block` has no effect") as caught:
        spec = compodsl.load(spec_file)
    assert len(caught) == 1  # the sliding block's damping is used
    assert [d.name for d in spec.decls] == ["puck", "slider"]  # type: ignore[union-attr]


def test_check_prints_warnings_and_passes(spec_file: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "compodsl", "check", str(spec_file)], capture_output=True, text=True,
                         cwd=spec_file.parent)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "warning[W209]" in out.stdout
    assert "1 file(s) checked, 0 error(s), 1 warning(s)" in out.stderr


def test_an_error_beside_a_warning_still_fails(spec_file: Path) -> None:
    spec_file.write_text(SPEC + "element broken = block(sise = 1)\n")
    with pytest.raises(compodsl.errors.CompoError) as err:
        compodsl.load(spec_file)
    assert [d.code for d in err.value.diagnostics] == ["E202"]


def test_the_cli_prints_a_warning_as_a_diagnostic_not_a_python_warning(spec_file: Path) -> None:
    """`compodsl run` meets warnings through the Python API (`compodsl.compile`); the user sees
    the diagnostic alone, not Python's `…/compodsl/program.py:152: CompoWarning:` prefix."""
    # `-o` as in `graph`, `export` and `render` (an unknown option would exit 2, not 1)
    out = subprocess.run([sys.executable, "-m", "compodsl", "run", str(spec_file), "-o", str(spec_file.parent / "o")],
                         capture_output=True, text=True, cwd=spec_file.parent)
    assert out.returncode == 1 and "E302" in out.stderr  # the spec has no universe to run
    assert out.stderr.startswith("puck.compo:2:") and "warning[W209]" in out.stderr
    assert "CompoWarning" not in out.stderr and ".py:" not in out.stderr


def test_a_compile_warning_shows_its_source_line(tmp_path: Path) -> None:
    """`compodsl.compile` (which `compodsl run` calls) renders a pass's warning as `compodsl
    check` does, with the spec line and a caret: the passes run on an IR without the
    loader's source map, so the line is read from the spec file (W324 here)."""
    text = (Path(__file__).parents[1] / "runtime" / "tiny_manip.compo").read_text()
    extra = "module spare[task](obs.target, obs.object, obs.ee) -> w = task_net\n"
    text = text.replace("module robot[robot]", extra + "module robot[robot]", 1)
    (tmp_path / "compodsl.toml").write_text("# project\n")
    path = tmp_path / "spare.compo"
    path.write_text(text)
    line = text.splitlines().index(extra.strip()) + 1
    with pytest.warns(CompoWarning) as caught:
        compodsl.compile(path)
    [w] = [str(c.message) for c in caught if "W324" in str(c.message)]
    assert "module `spare` does not feed the action" in w
    assert f"{line:>4} | {extra.strip()}" in w and "^" in w
