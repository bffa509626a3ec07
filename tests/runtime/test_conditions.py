"""`conditions = N` in the runtime: demonstration ep of a world starts from layout
ep mod N, and test position i from layout i, in every world (guided policy
search's training and test conditions)."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

import compodsl  # noqa: E402
from compodsl.runtime.collect import Setup, collect, jobs_for  # noqa: E402
from compodsl.runtime.evaluate import EvalJob, evaluate_world  # noqa: E402
from compodsl.runtime.plan import make_plan  # noqa: E402

HERE = Path(__file__).parent


def _spec(tmp_path: Path, evaluate: str = "positions = 2") -> tuple[Setup, compodsl.Program]:
    text = (HERE / "tiny_manip.compo").read_text().replace("  holdout arm3/horizontal",
                                                           "  conditions = 2\n  holdout arm3/horizontal")
    text = text.replace("  positions = 2\n", f"  {evaluate}\n", 1)
    path = tmp_path / "tiny_manip.compo"
    path.write_text(text)
    return Setup(str(path), None, "mujoco"), compodsl.compile(path)


def test_demonstration_ep_starts_from_layout_ep_mod_n(tmp_path: Path) -> None:
    setup, program = _spec(tmp_path)
    expert = make_plan(program, "quick").expert_for(program, program.world("arm2/horizontal")).as_job()
    [job] = jobs_for(setup, ["arm2/horizontal"], 0, 4, seed=0, noise=0.1,
                     experts={"arm2/horizontal": expert}, policy=None, chunk=4)
    data = collect(job)
    first = {int(ep): data["obs.object"][np.argmax(data["episode"] == ep)] for ep in range(4)}
    assert np.array_equal(first[0], first[2]) and np.array_equal(first[1], first[3])
    assert not np.array_equal(first[0], first[1])


def test_test_position_i_is_layout_i_in_every_world(tmp_path: Path) -> None:
    setup, program = _spec(tmp_path)
    plan = make_plan(program, "quick")
    assert plan.conditions == 2  # what report.json's `conditions` is written from
    starts = {}
    for world in ("arm2/horizontal", "arm3/horizontal"):  # a training world and the held-out one
        expert = plan.expert_for(program, program.world(world)).as_job()
        job = EvalJob(setup, world, "", 1, (("expert", "expert", None, None),), (0,), 4, 1, 5, expert,
                      "object_distance")
        values = evaluate_world(job)["values"]["expert"]
        assert values[0] == values[2] and values[1] == values[3]  # positions 3, 4 repeat layouts 1, 2
        assert values[0] != values[1]
        env = program.make_env(world)
        starts[world] = [env.reset(seed=9, options={"condition": p})[1]["positions"] for p in range(2)]
    assert starts["arm2/horizontal"] == starts["arm3/horizontal"]


def test_the_report_says_the_test_positions_are_the_conditions() -> None:
    from compodsl.runtime.report import markdown

    rep = {"spec": "grid.compo", "spec_sha256": "0" * 64, "backend": "mujoco", "budget": "quick", "seed": 0,
           "results": [{"world": "arm3/black", "split": "holdout", "method": "composed", "metric": "final_distance",
                        "value": 0.2, "episodes": 2}]}
    evaluations = [{"world": "arm3/black", "values": {"composed": [0.1, 0.3]}, "keys": [[0, 0, 0], [0, 1, 0]]}]
    assert "conditions" not in markdown(rep, evaluations, "grid", ["composed"])
    md = markdown({**rep, "conditions": 2}, evaluations, "grid", ["composed"])
    assert "`conditions = 2`: test position i starts from fixed layout i" in md


def test_test_episodes_that_replay_others_are_a_warning(tmp_path: Path) -> None:
    """W630: the episodes past one per layout are the same episodes again."""
    assert make_plan(_spec(tmp_path)[1], "quick").warnings == ()  # each layout once
    setup, program = _spec(tmp_path, "positions = 3\n  episodes = 2")
    [w] = make_plan(program, "quick").warnings
    lines = Path(setup.spec).read_text().splitlines()
    assert (w.code, w.severity) == ("W630", "warning")
    assert w.span is not None and lines[w.span.line - 1] == "  positions = 3"
    assert "position 3 replays layout 1 (position i + 2 is position i again)" in w.message
    assert "`episodes = 2` runs each test episode 2 times" in w.message
    [w] = make_plan(_spec(tmp_path, "positions = 2\n  seeds = [0, 1]")[1], "quick").warnings
    assert "`seeds = [0, 1]` runs each test episode once per seed" in w.message
    assert "replay layout" not in w.message
    [w] = make_plan(_spec(tmp_path, "positions = 5")[1], "quick").warnings  # 1-based: 3, 4, 5 are 1, 2, 1
    assert "positions 3-5 replay layouts 1-2 (position i + 2 is position i again)" in w.message
