"""The expert planner: it solves every sampled task, cleanly almost always."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from compodsl_grid import GridModel, compile_world
from grid_helpers import crafting_text, edit, load_text, picture

from compodsl.planner import PlanError, demonstrate, expected_changes, min_counts, skill_rule, solve
from compodsl.sequences import CountTest, Skill, TaskProgram, count_changes


def test_each_skill_is_achieved_by_the_rule_its_predicate_implies(model: GridModel, program: TaskProgram) -> None:
    want = {"chop_tree": "axe_chops_tree", "break_rock": "hammer_breaks_rock", "build_house": "hammer_builds_house",
            "make_bread": "axe_reaps_wheat", "eat_bread": "agent_eats_bread"}
    assert {n: skill_rule(model, s).name for n, s in program.skills.items()} == want


def test_a_skill_no_rule_achieves_is_a_plan_error(model: GridModel) -> None:
    with pytest.raises(PlanError, match="no rule of the crafting world achieves skill `grow_tree`"):
        skill_rule(model, Skill("grow_tree", (CountTest("tree", "increases"),)))


def test_the_noiseless_expert_solves_every_sampled_task(model: GridModel, program: TaskProgram) -> None:
    rng = np.random.default_rng(2026)
    tasks = [program.families["training"].draw(rng) for _ in range(300)]
    tasks += [program.families["eight"].draw(rng) for _ in range(30)]
    clean = 0
    for i, task in enumerate(tasks):
        d = solve(model, task, seed=10_000 + i)
        assert d.completed == len(task), [s.name for s in task]
        if d.clean:
            clean += 1
            changes = count_changes(d.states.counts[0], d.states.counts[-1], model.kinds)
            assert changes == expected_changes(model, task)
    # A clean run fires only its skills' own rules. A few layouts force a side
    # effect (bread on the only path to the tool): those runs are discarded.
    assert clean >= 0.97 * len(tasks)


def test_the_expert_drops_the_wrong_tool_fetches_the_right_one_and_goes_to_the_target(
        model: GridModel, program: TaskProgram) -> None:
    s = picture(model, ["..h", "", "....T"], agent=(0, 0), held="hammer")
    s.cells[0, 5, 5] = model.kind("axe")
    d = demonstrate(model, (program.skills["chop_tree"],), s, np.random.default_rng(0))
    assert d.success
    actions = d.actions.tolist()
    assert actions[0] == 5  # drop the hammer where it stands (the cell is free)
    assert 4 in actions  # pick up the axe
    assert d.states.cells[-1, 2, 4] == model.kind("sticks")
    assert len(d) == 1 + 10 + 1 + 4  # drop, 10 moves to the axe at (5, 5), pickup, 4 moves into the tree


def test_noise_makes_random_actions_and_failed_demos_are_flagged(model: GridModel, program: TaskProgram) -> None:
    rng = np.random.default_rng(5)
    demos = [solve(model, program.families["four"].draw(rng), seed=i, noise=0.3) for i in range(40)]
    assert any(not d.success for d in demos) and any(d.success for d in demos)
    for d in demos:
        if d.success:
            assert count_changes(d.states.counts[0], d.states.counts[-1], model.kinds) == \
                expected_changes(model, d.task)


def test_tasks_get_the_objects_they_need(model: GridModel, program: TaskProgram) -> None:
    task = (program.skills["build_house"],) * 4 + (program.skills["chop_tree"],)
    need = min_counts(model, task)
    assert need[model.kind("sticks")] == 4 and need[model.kind("tree")] == 1 and need[model.kind("hammer")] == 1
    assert solve(model, task, seed=3).completed == 5


def test_the_planner_follows_the_rules_in_the_spec(tmp_path: Path) -> None:
    # Chopping now needs the hammer: the expert must fetch the hammer instead.
    text = edit(crafting_text(), "rule axe_chops_tree { enter = tree holding = axe",
                "rule axe_chops_tree { enter = tree holding = hammer")
    text = edit(text, "rule hammer_builds_house { enter = sticks holding = hammer",
                "rule hammer_builds_house { enter = sticks holding = axe")
    model = compile_world(load_text(tmp_path, text))
    program = TaskProgram.from_spec(load_text(tmp_path, text))
    d = solve(model, (program.skills["chop_tree"],), seed=1)
    assert d.success
    held = d.states.held[d.actions.tolist().index(4) + 1]
    assert model.kinds[held - 1] == "hammer"
