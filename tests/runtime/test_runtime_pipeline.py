"""`compodsl run` end to end: reach_positions at the quick budget on both
backends (report schema, every world x method, artefacts, checkpoints that
load), and on a small spec: determinism, interrupt-then-resume equality, a
full disk (a diagnostic, then a resume to the same report)."""

from __future__ import annotations

import csv
import errno
import json
import math
import os
import re
import shutil
import statistics
import warnings
from pathlib import Path
from types import SimpleNamespace

import pytest

import compodsl
from compodsl import checkpoint
from compodsl.errors import CompoError, CompoWarning
from compodsl.runtime.run import RunOptions, open_state, run
from compodsl.runtime.train import Interrupted

REACH = Path("specs/modular/reach_positions.compo")
TINY = Path(__file__).parent / "tiny_reach.compo"
REPORT_KEYS = {"spec", "spec_sha256", "backend", "seed", "budget", "versions", "results"}
RESULT_KEYS = {"world", "split", "method", "metric", "value", "episodes"}


@pytest.mark.parametrize("backend", ["mujoco", "pybullet"])
def test_quick_run_of_reach_positions(tmp_path: Path, backend: str) -> None:
    out = tmp_path / "run"
    rep = run(RunOptions(REACH, backend=backend, budget="quick", out=out, progress=False))
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk == rep
    assert REPORT_KEYS <= set(rep) and rep["backend"] == backend and rep["budget"] == "quick"
    assert {"collection", "training", "evaluation", "rendering", "total"} <= set(rep["wall_time_s"])
    program = compodsl.compile(REACH)
    assert rep["spec_sha256"] == program.spec_sha256
    for r in rep["results"]:
        assert set(r) == RESULT_KEYS and r["episodes"] == 4 and r["value"] >= 0
    got = {(r["world"], r["method"]) for r in rep["results"]}
    for w in program.worlds:
        assert (w.name, "composed") in got and (w.name, "random") in got
        assert ((w.name, "wrong:task=red") in got) == (w.value("task") != "red")
    assert {r["split"] for r in rep["results"] if r["world"] == "arm4/black"} == {"holdout"}
    # the expert reference reaches what the policies are measured against
    assert max(r["value"] for r in rep["reference"]) < 0.1
    for name in ("report.md", "metrics.csv", "manifest.json", "plots/training_loss.png", "plots/evaluation.png"):
        assert (out / name).stat().st_size > 0, name
    md = (out / "report.md").read_text().splitlines()
    assert "## Held-out world `arm4/black`, per test position" in md
    # every image report.md shows is a file of the run
    shown = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", "\n".join(md))
    assert {"plots/evaluation.png", "plots/training_loss.png", "plots/final_frames.png"} <= set(shown)
    assert all((out / p).stat().st_size > 0 for p in shown)
    # under the held-out mean, its standard error over the episodes (here 4 test positions)
    with (out / "metrics.csv").open() as f:
        held = [float(r["value"]) for r in csv.DictReader(f) if r["world"] == "arm4/black" and r["method"] == "composed"]
    head = [c.strip() for c in next(ln for ln in md if ln.startswith("| test position")).split("|")]
    se_row = [c.strip() for c in next(ln for ln in md if ln.startswith("| standard error")).split("|")]
    assert len(head) == len(se_row) and len(held) == 4
    assert se_row[head.index("composed")] == f"{statistics.stdev(held) / math.sqrt(len(held)):.3f}"
    # Fig 3.9: the held-out world's final frames, every method at every test position
    assert rep["final_frames"] == "plots/final_frames.png" and (out / rep["final_frames"]).stat().st_size > 0
    frames = sorted(p.name for p in (out / "frames" / "arm4_black").iterdir())
    assert frames == sorted(f"{m}_p{i}.png" for m in ("composed", "random", "wrong_task-red", "expert")
                            for i in range(1, 5))
    # the manifest records the plan the run trained with (the quick budget has no step cap)
    plan = json.loads((out / "manifest.json").read_text())["plan"]
    assert plan["rounds"] == 3 and plan["demos"] == 2 and plan["batch"] == 25 and plan["threads"] == 1
    assert plan["updates"] is None and plan["updates_per_round"] is None and plan["precision"] in ("fp32", "bf16")
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert len(rows) == sum(r["episodes"] for r in rep["results"] + rep["reference"])
    bank = program.new_bank(5)
    assert set(checkpoint.load(bank, out / "checkpoints")) == set(checkpoint._members(bank))


def _tiny(out: Path, **kw: object) -> dict:
    return run(RunOptions(TINY, out=out, progress=False, **kw))  # type: ignore[arg-type]


def test_seeded_runs_are_deterministic_and_resume_equals_uninterrupted(tmp_path: Path) -> None:
    a = _tiny(tmp_path / "a")
    b = _tiny(tmp_path / "b")
    assert a["results"] == b["results"] and a["reference"] == b["reference"]
    other = _tiny(tmp_path / "c", seed=1)
    assert other["results"] != a["results"]

    # interrupted in the middle of the DAgger round's training, then resumed
    with pytest.raises(Interrupted):
        _tiny(tmp_path / "r", stop_after="train:1@2")
    state = json.loads((tmp_path / "r" / "state.json").read_text())
    assert state["done"] == ["collect:0", "train:0", "collect:1"]
    resumed = _tiny(tmp_path / "r", resume=True)
    assert resumed["results"] == a["results"]
    assert (tmp_path / "r" / "metrics.csv").read_text() == (tmp_path / "a" / "metrics.csv").read_text()

    # interrupted between stages (after a collection), then resumed
    with pytest.raises(Interrupted):
        _tiny(tmp_path / "s", stop_after="collect:1")
    assert _tiny(tmp_path / "s", resume=True)["results"] == a["results"]


def test_a_full_disk_stops_the_run_with_a_diagnostic_and_resume_finishes_it(tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    a = _tiny(tmp_path / "a")
    fsync = os.fsync

    def full_after_round_0(fd: int) -> None:  # as a real full disk does: the write fails, naming no file
        if "round1" in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        fsync(fd)

    monkeypatch.setattr(os, "fsync", full_after_round_0)
    with pytest.raises(CompoError) as e:
        _tiny(tmp_path / "r")
    (d,) = e.value.diagnostics
    assert d.code == "E628" and "No space left on device" in d.message, d.message
    assert str(tmp_path / "r" / "data" / "round1") in d.message and d.hint is not None and "--resume" in d.hint
    assert not [p for p in (tmp_path / "r").rglob("*") if p.name.endswith(".tmp")]  # nothing half-written
    monkeypatch.undo()
    assert _tiny(tmp_path / "r", resume=True)["results"] == a["results"]


def test_a_disk_too_small_for_the_rounds_is_warned_of_after_round_0(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(shutil, "disk_usage", lambda _: SimpleNamespace(total=10**9, used=10**9 - 1000, free=1000))
    with pytest.raises(Interrupted), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _tiny(tmp_path / "r", stop_after="collect:0")
    (w,) = [w for w in caught if issubclass(w.category, CompoWarning)]
    assert "W628" in str(w.message) and "1.0 kB is free" in str(w.message), w.message


def test_resume_refuses_another_configuration(tmp_path: Path) -> None:
    with pytest.raises(Interrupted):
        _tiny(tmp_path / "r", stop_after="collect:0")
    with pytest.raises(CompoError, match="another seed"):
        _tiny(tmp_path / "r", seed=3, resume=True)


def test_resume_refuses_a_run_trained_in_another_precision(tmp_path: Path) -> None:
    # `precision = "auto"` resolves per machine: a run begun where bf16 is native and resumed where it
    # is not (or the other way) would not end with the uninterrupted run's report
    identity = {"spec": "s.compo", "spec_sha256": "ab", "backend": "mujoco", "seed": 0, "budget": "quick",
                "versions": {}}
    open_state(tmp_path, identity, resume=False, precision="bf16")
    assert open_state(tmp_path, identity, resume=True, precision="bf16")["identity"]["precision"] == "bf16"
    with pytest.raises(CompoError, match="trained in bf16, and this machine trains the spec in fp32") as e:
        open_state(tmp_path, identity, resume=True, precision="fp32")
    assert "same bf16 support" in str(e.value.diagnostics[0].hint)
    # a folder written before the state recorded its precision resumes as before
    state = json.loads((tmp_path / "state.json").read_text())
    del state["identity"]["precision"]
    (tmp_path / "state.json").write_text(json.dumps(state))
    assert open_state(tmp_path, identity, resume=True, precision="fp32")["identity"]["precision"] == "fp32"


def test_missing_budget_is_a_diagnostic(tmp_path: Path) -> None:
    with pytest.raises(CompoError, match="no budget `full`") as e:
        _tiny(tmp_path / "x", budget="full")
    assert e.value.diagnostics[0].span is not None


def test_threads_apply_to_the_run_and_are_restored(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`--threads N` sets torch's threads while the run trains and evaluates, and leaves the caller's as they were."""
    import torch

    from compodsl.runtime import run as run_module

    seen: list[int] = []
    real = run_module._run

    def spy(opts: RunOptions, executor: object) -> dict:
        seen.append(torch.get_num_threads())
        return real(opts, executor)  # type: ignore[arg-type]

    monkeypatch.setattr(run_module, "_run", spy)
    before = torch.get_num_threads()
    _tiny(tmp_path / "t", threads=2)
    _tiny(tmp_path / "u")
    assert seen == [2, 1] and torch.get_num_threads() == before
