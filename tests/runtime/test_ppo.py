"""PPO fine-tuning (compodsl.runtime.ppo) and its place in `compodsl run`.

On the small drawer universe (tests/runtime/tiny_manip.compo): the plan
reads the spec's PPO blocks; a run writes Fig 3.7's learning curves into
report.json, report.md and plots/; seeded runs are equal; a run
interrupted inside a PPO block and resumed equals an uninterrupted one;
GAE matches its definition; the spec mistakes are diagnostics.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import compodsl
from compodsl.cli import app
from compodsl.errors import CompoError
from compodsl.runtime.plan import finetune_plans, make_plan
from compodsl.runtime.ppo import FinetuneJob, finetune, gae, sizes
from compodsl.runtime.run import RunOptions, run
from compodsl.runtime.train import Interrupted

TINY = Path(__file__).parent / "tiny_manip.compo"


@pytest.fixture(scope="module")
def program() -> compodsl.program.Program:
    return compodsl.compile(TINY)


def test_plan_reads_the_ppo_blocks(program: compodsl.program.Program) -> None:
    plan = make_plan(program, "quick")
    assert plan.metric == "object_distance" and plan.train.demos == 2  # the supervised block, not a PPO one
    composed, scratch = finetune_plans(program, "quick", "modules")
    assert (composed.name, composed.init, composed.shaping, composed.after) == ("composed", "composed", False,
                                                                                ("modules",))
    assert (scratch.init, scratch.shaping, scratch.steps, scratch.curve_every) == ("scratch", True, 160, 80)
    assert sizes(scratch, 40) == (2, 2)  # 80 steps an update = 2 envs x 40 steps; 160 steps = 2 updates
    assert sizes(replace(scratch, steps=161), 40) == (2, 3)  # rounded up to whole updates


def _spec_with(tmp_path: Path, old: str, new: str) -> Path:
    text = TINY.read_text()
    assert old in text
    path = tmp_path / "spec.compo"
    path.write_text(text.replace(old, new))
    return path


def test_composed_init_without_after_is_a_diagnostic(tmp_path: Path) -> None:
    spec = _spec_with(tmp_path, '  after = ["modules"]\n', "")
    with pytest.raises(CompoError, match=r"E651.*does not name the block that trains them") as e:
        finetune_plans(compodsl.compile(spec), "quick", "modules")
    assert e.value.diagnostics[0].span is not None and 'after = ["modules"]' in str(e.value)


def test_ppo_without_steps_is_a_diagnostic(tmp_path: Path) -> None:
    spec = _spec_with(tmp_path, "  budget quick { steps = 160 }\n}\n\nevaluate", "}\n\nevaluate")
    with pytest.raises(CompoError, match="E652"):
        finetune_plans(compodsl.compile(spec), "quick", "modules")


def test_ppo_on_two_worlds_is_a_diagnostic(tmp_path: Path) -> None:
    spec = _spec_with(tmp_path, '''  worlds = ["arm3/horizontal"]
  method = ppo(init = scratch''', '''  worlds = ["arm3/horizontal", "arm2/horizontal"]
  method = ppo(init = scratch''')
    with pytest.raises(CompoError, match=r"E620.*lists 2 worlds"):
        finetune_plans(compodsl.compile(spec), "quick", "modules")


def test_gae_matches_its_definition() -> None:
    g = torch.Generator().manual_seed(0)
    r, v, last = torch.randn(6, 3, generator=g), torch.randn(6, 3, generator=g), torch.randn(3, generator=g)
    gamma, lam = 0.9, 0.8
    nxt = torch.cat([v[1:], last[None]])
    delta = r + gamma * nxt - v
    want = torch.stack([sum((gamma * lam) ** (k - t) * delta[k] for k in range(t, 6)) for t in range(6)])
    assert torch.allclose(gae(r, v, last, gamma, lam), want, atol=1e-6)
    # lam = 1 with a zero critic: the discounted return-to-go plus the bootstrap
    ones = gae(torch.ones(4, 1), torch.zeros(4, 1), torch.zeros(1), 0.5, 1.0)
    assert torch.allclose(ones[:, 0], torch.tensor([1.875, 1.75, 1.5, 1.0]))


def test_finetune_resumes_to_the_same_curve(program: compodsl.program.Program, tmp_path: Path) -> None:
    (plan,) = [p for p in finetune_plans(program, "quick", "modules") if p.init == "scratch"]
    plan = replace(plan, steps=240)  # 3 updates
    whole = finetune(FinetuneJob(plan, program, "mujoco", 3, None, tmp_path / "whole"))
    with pytest.raises(Interrupted):
        finetune(FinetuneJob(plan, program, "mujoco", 3, None, tmp_path / "cut", stop_after_update=1))
    resumed = finetune(FinetuneJob(plan, program, "mujoco", 3, None, tmp_path / "cut"))
    strip = [{k: v for k, v in r.items() if k != "seconds"} for r in whole]
    assert [{k: v for k, v in r.items() if k != "seconds"} for r in resumed] == strip
    assert [r["steps"] for r in whole] == [0, 80, 160]
    assert whole[0]["std"] != whole[-1]["std"]  # the log std is learnt
    other = finetune(FinetuneJob(plan, program, "mujoco", 4, None, tmp_path / "seed4"))
    assert [r["cost"] for r in other] != [r["cost"] for r in whole]  # the seed matters


def test_run_reports_learning_curves_and_resumes_inside_ppo(tmp_path: Path) -> None:
    a = run(RunOptions(TINY, out=tmp_path / "a", progress=False))
    curves = a["learning_curves"]
    assert [c["run"] for c in curves] == ["composed", "scratch"]
    for c in curves:
        assert c["world"] == "arm3/horizontal" and c["steps"] == [0, 80] and c["steps_run"] == 160
        assert len(c["cost"]) == len(c["final"]) == 2 and c["start"] == pytest.approx(0.3)
        assert c["threshold"] == pytest.approx(0.15)
        for key, measure in (("steps_to_threshold", "cost"), ("steps_to_threshold_final", "final")):
            reached = [s for s, v in zip(c["steps"], c[measure], strict=True) if v <= c["threshold"]]
            assert c[key] == (reached[0] if reached else None)
    assert (curves[0]["init"], curves[0]["shaping"], curves[1]["shaping"]) == ("composed", False, True)
    assert {r["metric"] for r in a["results"]} == {"object_distance(last=5)"}
    assert (tmp_path / "a" / "plots" / "learning_curves.png").stat().st_size > 0
    md = (tmp_path / "a" / "report.md").read_text()
    assert "PPO learning curves on `arm3/horizontal`" in md
    assert "![learning curves](plots/learning_curves.png)" in md
    with pytest.raises(Interrupted):
        run(RunOptions(TINY, out=tmp_path / "b", progress=False, stop_after="ppo:scratch@1"))
    b = run(RunOptions(TINY, out=tmp_path / "b", progress=False, resume=True))
    assert b["learning_curves"] == curves and b["results"] == a["results"]
    on_disk = json.loads((tmp_path / "b" / "report.json").read_text())
    assert on_disk["learning_curves"] == curves


def test_a_spec_with_only_ppo_blocks_says_compodsl_run_needs_a_supervised_one(tmp_path: Path) -> None:
    text = TINY.read_text()
    start = text.index("train modules {")
    text = text[:start] + text[text.index("train composed {"):]
    text = text.replace('  after = ["modules"]\n', "").replace('  runs = ["modules"]\n', '  runs = ["scratch"]\n')
    path = tmp_path / "ppo_only.compo"
    path.write_text(text)
    with pytest.raises(CompoError) as err:
        make_plan(compodsl.compile(path), "quick")
    (d,) = err.value.diagnostics
    assert d.code == "E629"
    assert d.message.startswith("every train block of the spec is PPO fine-tuning (`composed`, `scratch`)")
    assert d.span is not None and text.splitlines()[d.span.line - 1].startswith("train composed {")
    # a valid spec that `compodsl run` does not run: `check` leaves it to `run`
    assert CliRunner().invoke(app, ["check", str(path)]).exit_code == 0
