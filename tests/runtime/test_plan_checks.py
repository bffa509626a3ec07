"""The run plan's static checks: a task that no expert of the train block demonstrates is a
diagnostic at the expert setting (E612), from `make_plan` and from `compodsl check`, before
anything is simulated."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

import compodsl
from compodsl.cli import app
from compodsl.errors import CompoError
from compodsl.runtime.plan import make_plan

TINY = Path(__file__).parent / "tiny_reach.compo"
REACH_EXPERT = "  expert = reach_osc(gain = 8.0)\n"
PUSH_ONLY = "  expert = push_waypoints(gain = 48.0)\n"


def _push_only() -> str:
    text = TINY.read_text()
    assert REACH_EXPERT in text
    return text.replace(REACH_EXPERT, PUSH_ONLY)


def test_a_task_no_expert_demonstrates_is_an_error_at_the_expert_setting() -> None:
    text = _push_only()
    with pytest.raises(CompoError) as err:
        make_plan(compodsl.compile(compodsl.parse(text, str(TINY))), "quick")
    (d,) = err.value.diagnostics
    assert d.code == "E612"
    assert d.message == "no expert of the train block demonstrates `reach` (tasks `red`, `blue`)"
    assert d.hint == "add an expert that handles it, e.g. one of: reach_osc"
    assert d.span is not None and d.span.line == text[:text.index(PUSH_ONLY)].count("\n") + 1


def test_check_reports_it_and_the_shipped_expert_checks_clean(tmp_path: Path) -> None:
    bad = tmp_path / "push_only.compo"
    bad.write_text(_push_only())
    out = CliRunner().invoke(app, ["check", str(bad)])
    assert out.exit_code == 1
    assert "error[E612]" in out.output and "push_waypoints" in out.output
    good = tmp_path / "tiny.compo"
    good.write_text(TINY.read_text())
    assert CliRunner().invoke(app, ["check", str(good)]).exit_code == 0
