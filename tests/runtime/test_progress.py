"""A run's progress display: finished per-world bars become one line."""

from __future__ import annotations

import pytest

from compodsl.runtime.run import Progress


def test_collapse_replaces_finished_bars_by_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with Progress(True) as bars:
        ticks = [bars.task(f"expert 0 arm3/{c}", 2) for c in ("red", "green")]
        for tick in ticks:
            tick(2, "")
        kept = bars.task("train round 0", 5)
        bars.collapse(ticks, "expert 0: 2 worlds x 2 episodes collected in 0.1 s")
        assert [t.description for t in bars.bar.tasks] == ["train round 0"]
        kept(5, "")
    assert "expert 0: 2 worlds x 2 episodes collected in 0.1 s" in capsys.readouterr().err


def test_without_a_display_nothing_happens() -> None:
    with Progress(False) as bars:
        tick = bars.task("expert 0 arm3/red", 2)
        tick(2, "")
        bars.collapse([tick], "ignored")
        assert bars.bar is None
