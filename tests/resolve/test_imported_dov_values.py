"""`dov.value` names a value of a dov declared in an imported file too."""

from pathlib import Path

import pytest

import compodsl
from compodsl.errors import CompoError

LIB = """compodsl 1
element b = block(size = 0.2)
dov task { red = reach(target = b) green = reach(target = b) }
"""


def write(tmp_path: Path, main: str) -> Path:
    (tmp_path / "lib.compo").write_text(LIB)
    path = tmp_path / "main.compo"
    path.write_text(main)
    return path


def test_wrong_baseline_may_name_an_imported_dov_value(tmp_path: Path) -> None:
    spec = compodsl.load(write(tmp_path, """compodsl 1
import "lib.compo"
evaluate { baselines = [random, wrong(lib.task.red)] }
"""))
    assert spec.library["lib"].local("task") is not None


def test_unknown_value_of_an_imported_dov_is_reported(tmp_path: Path) -> None:
    with pytest.raises(CompoError) as err:
        compodsl.load(write(tmp_path, """compodsl 1
import "lib.compo"
evaluate { baselines = [wrong(lib.task.blue)] }
"""))
    d = err.value.diagnostics[0]
    assert d.code == "E113"
    assert "`lib.task` has no value `blue`" in d.message
    assert d.span is not None and (d.span.line, d.span.column) == (3, 31)
