"""`compodsl run` on a task-sequence spec (Chapter 6): the quick budget end
to end through the runtime's dispatch, its report contract, and a run
interrupted mid-training that resumes to the same report."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from compodsl_grid import compile_world
from grid_helpers import ROOT
from safetensors.torch import load_file

from compodsl import cpv
from compodsl.datasets import build_paired
from compodsl.errors import CompoError
from compodsl.program import compile
from compodsl.runtime.plan import is_task_sequence
from compodsl.runtime.run import Progress, RunOptions, run
from compodsl.runtime.sequence_run import SeedJob, run_side_by_side
from compodsl.runtime.train import Interrupted, native_bf16
from compodsl.sequences import TaskProgram

SPEC = ROOT / "specs" / "cpv" / "crafting.compo"
CASES = ["four_skills", "eight_skills", "sixteen_skills", "one_plus_one", "two_two", "four_four"]


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("quick")
    return run(RunOptions(SPEC, budget="quick", out=out, progress=False)), out


def test_a_crafting_spec_goes_to_the_task_sequence_pipeline() -> None:
    assert is_task_sequence(compile(SPEC).spec)
    assert not is_task_sequence(compile(ROOT / "specs" / "modular" / "reach_colors.compo").spec)


def test_the_quick_run_reports_every_table_6_1_case(quick: tuple[dict[str, Any], Path]) -> None:
    rep, out = quick
    assert rep["backend"] == "grid" and rep["budget"] == "quick" and len(rep["spec_sha256"]) == 64
    assert [r["world"] for r in rep["results"]] == CASES  # the quick budget drops the `random` baseline
    for r in rep["results"]:
        assert r["method"] == "composed" and r["metric"] == "success_percent" and r["seeds"] == [0]
        assert r["episodes"] == 4 and 0.0 <= r["value"] <= 100.0
    # the planner told the tasks solves the same episodes: the episodes are solvable in their horizons
    assert np.mean([r["value"] for r in rep["reference"]]) >= 75.0
    assert json.loads((out / "report.json").read_text())["results"] == rep["results"]
    md = (out / "report.md").read_text()
    assert "CPV-Full (ours)" in md and "| **CPV-Full** | 73±2 | 40±3 | 28±6 | 76±3 | 64±6 | 30±10 |" in md
    rows = (out / "metrics.csv").read_text().splitlines()
    assert rows[0] == "case,method,seed,episode,success" and len(rows) == 1 + len(CASES) * 2 * 4
    assert sorted(p.name for p in (out / "checkpoints" / "seed0").glob("*.safetensors")) == [
        "embedding.g.safetensors", "policy.safetensors"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["data"]["pairs"] == 200 and manifest["plan"]["image_peak"] == 255.0
    # the spec's `precision = "auto"`, resolved on this machine
    assert manifest["plan"]["precision"] == ("bf16" if native_bf16() else "fp32")
    assert ("bfloat16 autocast" if native_bf16() else "Forward pass in float32") in md
    assert json.loads((out / "state.json").read_text())["done"] == ["data", "train:0", "evaluate:0", "report"]


def test_an_interrupted_run_resumes_to_the_same_report(quick: tuple[dict[str, Any], Path], tmp_path: Path) -> None:
    rep, _ = quick
    opts = RunOptions(SPEC, budget="quick", out=tmp_path, progress=False, stop_after="train:0@1")
    with pytest.raises(Interrupted):
        run(opts)
    state = json.loads((tmp_path / "state.json").read_text())
    assert state["done"] == ["data"] and (tmp_path / "train" / "seed0" / "latest" / "trainer.json").is_file()
    again = run(RunOptions(SPEC, budget="quick", out=tmp_path, progress=False, resume=True))
    assert again["results"] == rep["results"] and again["reference"] == rep["reference"]
    assert again["training"][0]["final"] == rep["training"][0]["final"]
    assert rep["training"][0]["resumed_at_step"] == 0 and again["training"][0]["resumed_at_step"] == 1


def test_trainer_state_round_trips_mid_training() -> None:
    """Six steps straight equal three, a save and load into a fresh trainer, and three more."""
    torch.set_num_threads(1)
    program = compile(SPEC)
    world = compile_world(program.spec)
    tasks = TaskProgram.from_spec(program.spec)
    assert tasks.expert is not None
    data = build_paired(world, tasks.expert.family, pairs=12, seed=1, progress=False)
    settings = cpv.train_settings(program.spec, "quick").model_copy(update={"batch": 4})

    def trainer() -> cpv.Trainer:
        return cpv.Trainer(cpv.PlanPolicy(program, bank=program.new_bank(5)), world, data, settings, seed=5,
                           steps=6, peak=255.0)

    straight = trainer()
    straight.run(6)
    first = trainer()
    first.run(3)
    tensors, meta = first.state()
    second = trainer()
    second.policy.load_state_dict(first.policy.state_dict())
    second.load_state(tensors, json.loads(json.dumps(meta)))
    second.run(6)
    for a, b in zip(straight.policy.parameters(), second.policy.parameters(), strict=True):
        assert torch.equal(a, b)


def test_the_naive_variant_runs_from_its_spec_the_same_way(tmp_path: Path) -> None:
    """No plan vector: compositions average the references' frames (`combine = "mean"`)."""
    rep = run(RunOptions(ROOT / "specs" / "cpv" / "crafting_naive.compo", budget="quick", out=tmp_path,
                         progress=False))
    assert [r["world"] for r in rep["results"]] == CASES
    assert "| **Naive (ours)** |" in (tmp_path / "report.md").read_text()


@pytest.fixture(scope="module")
def two_seeds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quick budget with seeds 0 and 1 (a copy of specs/cpv/crafting.compo beside a copy of specs/lib)."""
    root = tmp_path_factory.mktemp("specs")
    shutil.copytree(ROOT / "specs" / "lib", root / "lib")
    shutil.copy(ROOT / "specs" / "compodsl.toml", root)
    (root / "cpv").mkdir()
    text = SPEC.read_text()
    assert "budget quick { seeds = [0]" in text
    (root / "cpv" / "crafting.compo").write_text(text.replace("budget quick { seeds = [0]", "budget quick { seeds = [0, 1]"))
    return root / "cpv" / "crafting.compo"


@pytest.fixture(scope="module")
def in_turn(two_seeds: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("in_turn")
    return run(RunOptions(two_seeds, budget="quick", out=out, progress=False, workers=1)), out


def _same_report(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert a["results"] == b["results"] and a["reference"] == b["reference"]
    assert [t["final"] for t in a["training"]] == [t["final"] for t in b["training"]]
    assert [t["seed"] for t in a["training"]] == [0, 1]


def test_seeds_side_by_side_equal_seeds_in_turn(two_seeds: Path, in_turn: tuple[dict[str, Any], Path],
                                                tmp_path: Path) -> None:
    """Two worker processes, one per seed, write the report and checkpoints of one process training
    the seeds one after another."""
    inline, inline_out = in_turn
    assert "seeds_side_by_side" not in json.loads((inline_out / "state.json").read_text())
    side = run(RunOptions(two_seeds, budget="quick", out=tmp_path, progress=False, workers=2))
    _same_report(inline, side)
    assert json.loads((tmp_path / "state.json").read_text())["seeds_side_by_side"] == 2
    for s in (0, 1):
        for f in (inline_out / "checkpoints" / f"seed{s}").glob("*.safetensors"):
            a, b = load_file(f), load_file(tmp_path / "checkpoints" / f"seed{s}" / f.name)
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_run_interrupted_in_training_resumes_side_by_side(two_seeds: Path, in_turn: tuple[dict[str, Any], Path],
                                                           tmp_path: Path) -> None:
    """Stopped after seed 0's first checkpoint; the resumed run's workers continue seed 0 from that
    checkpoint and train seed 1 beside it, to the report of a run never interrupted."""
    with pytest.raises(Interrupted):
        run(RunOptions(two_seeds, budget="quick", out=tmp_path, progress=False, stop_after="train:0@1"))
    assert json.loads((tmp_path / "state.json").read_text())["done"] == ["data"]
    again = run(RunOptions(two_seeds, budget="quick", out=tmp_path, progress=False, resume=True, workers=2))
    assert json.loads((tmp_path / "state.json").read_text())["seeds_side_by_side"] == 2
    _same_report(in_turn[0], again)
    assert [t["resumed_at_step"] for t in again["training"]] == [1, 0]  # seed 0 went on from its checkpoint


def test_a_worker_killed_mid_training_stops_the_run_with_a_diagnostic(two_seeds: Path, tmp_path: Path) -> None:
    """A worker gone without a word (the out-of-memory killer, a signal) is E648 naming its seed, not a
    hang, while the other worker keeps sending its progress."""
    jobs = [SeedJob(str(two_seeds), 0, "quick", str(tmp_path), str(tmp_path / "data"), k, k, False, "fp32") for k in (0, 1)]
    caught: list[BaseException] = []

    def side() -> None:
        try:
            run_side_by_side(jobs, 2, Progress(False), lambda k, done: None)
        except BaseException as e:  # noqa: BLE001 - handed to the test's thread
            caught.append(e)

    thread = threading.Thread(target=side)
    thread.start()
    deadline = time.monotonic() + 60
    while not (workers := [p for p in mp.active_children() if p.name == "compodsl-seed1"]):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert workers[0].pid is not None
    os.kill(workers[0].pid, signal.SIGKILL)
    thread.join(60)
    assert not thread.is_alive() and len(caught) == 1 and isinstance(caught[0], CompoError)
    assert "E648" in str(caught[0]) and "seed 1" in str(caught[0])
    assert not [p for p in mp.active_children() if p.name.startswith("compodsl-seed")]  # the other one stopped too
