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


def test_a_log_gets_one_line_per_stage(capsys: pytest.CaptureFixture[str]) -> None:
    with Progress(False, log=True) as bars:
        worlds = [bars.task(f"expert 0 arm3/{c}", 2, log=False) for c in ("red", "green")]
        for tick in worlds:
            tick(2, "")
        bars.collapse(worlds, "expert 0: 2 worlds x 2 episodes collected in 0.1 s")
        train = bars.task("train round 0 (40 rows)", 5)
        train(1, "loss 1.0 val 1.2")
        train(1, "loss 0.9 val 1.1")  # then early stopping: the stage ends short of its total
        evaluate = bars.task("evaluate worlds", 2)
        evaluate(1, "arm3/red")
        evaluate(1, "arm3/green")
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(" in ")[0] for line in lines] == [
        "expert 0: 2 worlds x 2 episodes collected", "train round 0 (40 rows): 2/5", "evaluate worlds: 2/2"]
    assert lines[1].endswith(", loss 0.9 val 1.1") and lines[2].endswith(", arm3/green")


def test_a_long_stage_logs_while_it_runs(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(Progress, "LOG_EVERY", 0.0)
    with Progress(False, log=True) as bars:
        tick = bars.task("train round 1 (9 rows)", 3)
        for _ in range(3):
            tick(1, "")
    assert capsys.readouterr().err.count("train round 1 (9 rows): ") == 3  # 1/3, 2/3 and the end
