"""`compodsl worlds`, `compile` and `graph` on the command line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from compodsl.cli import app
from compodsl.passes import NAMES

runner = CliRunner()
SPEC = "specs/modular/reach_colors.compo"


def test_worlds_json_is_the_design_contract() -> None:
    r = runner.invoke(app, ["worlds", SPEC, "--format", "json"])
    assert r.exit_code == 0, r.output
    worlds = json.loads(r.stdout)
    assert len(worlds) == 12
    assert worlds[-1] == {"name": "arm4/black", "values": {"robot": "arm4", "task": "black"}, "split": "holdout"}
    assert all(set(w) == {"name", "values", "split"} for w in worlds)
    assert sum(w["split"] == "holdout" for w in worlds) == 1


def test_worlds_text() -> None:
    r = runner.invoke(app, ["worlds", SPEC])
    assert r.exit_code == 0
    assert r.stdout.splitlines()[-1] == "arm4/black\tholdout"


@pytest.mark.parametrize("name", NAMES)
def test_dump_after_each_pass(name: str) -> None:
    r = runner.invoke(app, ["compile", SPEC, "--dump-after", name])
    assert r.exit_code == 0, r.output
    assert r.stdout.strip()


def test_compile_errors_are_diagnostics_not_tracebacks() -> None:
    r = runner.invoke(app, ["compile", "tests/compiler/specs/coverage_gap.compo"])
    assert r.exit_code == 1
    assert "error[E310]" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["compile", SPEC, "--dump-after", "shapes"])
    assert r.exit_code == 2 and "did you mean `infer_shapes`" in r.output
    r = runner.invoke(app, ["graph", SPEC, "-o", "x.jpg"])
    assert r.exit_code == 2


@pytest.mark.parametrize("suffix", [".dot", ".png", ".svg"])
def test_graph_files(tmp_path: Path, suffix: str) -> None:
    out = tmp_path / f"g{suffix}"
    r = runner.invoke(app, ["graph", SPEC, "-o", str(out)])
    assert r.exit_code == 0, r.output
    data = out.read_bytes()
    if suffix == ".dot":
        text = data.decode()
        assert text.startswith("digraph modules {")
        assert '"task[black]" -> "robot[arm4]" [style=dashed' in text  # composed only in the held-out world
        assert '"task[black]" -> "robot[arm3]";' in text  # the same task module, shared by a training world
    elif suffix == ".png":
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    else:
        assert b"<svg" in data[:400]


def test_check_runs_the_passes_on_a_spec_with_a_universe() -> None:
    """An editor runs `check`: a coverage gap or an observation no task can give is an error
    there, not first at `compodsl run`; a library (no universe) has nothing for the passes."""
    gap = runner.invoke(app, ["check", "tests/compiler/specs/coverage_gap.compo"])
    assert gap.exit_code == 1 and "error[E310]" in gap.stdout, gap.output
    reads = runner.invoke(app, ["check", "--format", "json", "tests/compiler/specs/task_reads.compo"])
    assert reads.exit_code == 1 and [d["code"] for d in json.loads(reads.stdout)] == ["E442"]
    assert runner.invoke(app, ["check", "specs/lib/arms.compo", "tests/compiler/specs/base.compo"]).exit_code == 0
