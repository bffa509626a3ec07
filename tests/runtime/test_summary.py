"""`compodsl summary`: reports of many runs grouped by spec, backend and budget,
with mean ± sample sd over seeds checked against hand computations, held-out
multiples, the backend ratio, and the usage errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from compodsl.cli import app
from compodsl.runtime.summary import SummaryError, backend_ratios, load_reports, summarize, to_markdown

METRIC = "final_distance(last=5)"


def report(folder: Path, seed: int, backend: str, composed: float, random: float, train: float,
           spec: str = "specs/modular/reach.compo", sha: str = "a") -> Path:
    folder.mkdir(parents=True)
    rows = [{"world": "arm3/red", "split": "train", "method": "composed", "metric": METRIC, "value": train,
             "episodes": 4},
            {"world": "arm4/black", "split": "holdout", "method": "composed", "metric": METRIC, "value": composed,
             "episodes": 4},
            {"world": "arm4/black", "split": "holdout", "method": "random", "metric": METRIC, "value": random,
             "episodes": 4}]
    (folder / "report.json").write_text(json.dumps({"spec": spec, "spec_sha256": sha, "backend": backend,
                                                    "seed": seed, "budget": "full", "versions": {},
                                                    "results": rows}))
    return folder


@pytest.fixture
def runs(tmp_path: Path) -> list[Path]:
    return [report(tmp_path / "mj1", 1, "mujoco", 0.2, 1.0, 0.10),
            report(tmp_path / "mj0", 0, "mujoco", 0.1, 1.2, 0.05),
            report(tmp_path / "pb0", 0, "pybullet", 0.12, 1.1, 0.07, spec="/copy/modular/reach.compo", sha="b")]


def test_groups_means_and_sample_sd_over_seeds(runs: list[Path]) -> None:
    mj, pb = summarize(load_reports(runs))
    assert (mj.spec, mj.backend, mj.seeds, pb.seeds) == ("reach.compo", "mujoco", (0, 1), (0,))
    held = mj.row("arm4/black", "composed")
    assert held is not None and held.values == (0.1, 0.2) and held.split == "holdout"
    assert held.mean == pytest.approx(0.15) and held.std == pytest.approx(0.0707107, abs=1e-6)  # |0.1-0.2|/sqrt 2
    assert (held.min, held.max) == (0.1, 0.2)
    assert mj.multiples("arm4/black") == {"random": pytest.approx(1.1 / 0.15)}
    single = pb.row("arm4/black", "composed")
    assert single is not None and single.std is None and pb.spec_paths == ("/copy/modular/reach.compo",)
    (ratio,) = backend_ratios([mj, pb])
    assert (ratio.backend, ratio.against, ratio.world) == ("pybullet", "mujoco", "arm4/black")
    assert ratio.ratio == pytest.approx(0.12 / 0.15)
    md = to_markdown([mj, pb])
    assert "| arm4/black | holdout | **0.150 ± 0.071** | **1.100 ± 0.141** |" in md
    assert "pybullet / mujoco = 0.80" in md


def test_a_changed_spec_is_noted_and_a_seed_twice_is_refused(tmp_path: Path, runs: list[Path]) -> None:
    changed = report(tmp_path / "mj2", 2, "mujoco", 0.3, 1.0, 0.1, sha="c")
    (mj, _) = summarize(load_reports([*runs, changed]))
    assert mj.spec_sha256 == ("a", "c")
    again = report(tmp_path / "mj0b", 0, "mujoco", 0.3, 1.0, 0.1)
    with pytest.raises(SummaryError, match="more than one run of a seed") as err:
        summarize(load_reports([*runs, again]))
    # only the clashing seed's runs are named, not every run of the group
    clash = str(err.value).partition("(")[2]
    assert "mj0b" in clash and "mj0" in clash.replace("mj0b", "") and "mj1" not in clash


def test_cli_tables_json_and_usage_errors(tmp_path: Path, runs: list[Path]) -> None:
    out = CliRunner().invoke(app, ["summary", *map(str, runs)])
    assert out.exit_code == 0, out.output
    assert "reach.compo on mujoco (full), seeds 0, 1" in out.output and "0.150 ± 0.071" in out.output
    data = json.loads(CliRunner().invoke(app, ["summary", *map(str, runs), "--format", "json"]).output)
    assert [g["backend"] for g in data["groups"]] == ["mujoco", "pybullet"]
    assert data["backend_ratios"][0]["ratio"] == pytest.approx(0.8)
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    bad = CliRunner().invoke(app, ["summary", str(runs[0]), str(unfinished)])
    assert bad.exit_code == 2 and "no report.json" in bad.output and "--resume" in bad.output
    typo = CliRunner().invoke(app, ["summary", str(tmp_path / "mj9")])
    assert typo.exit_code == 2 and "no such run folder or report" in typo.output
    assert "mj0" in typo.output and "--resume" not in typo.output  # the folders beside it, not a resume hint
