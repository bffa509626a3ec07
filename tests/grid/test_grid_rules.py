"""Every crafting rule, constraint and transformation, on both steppers.

Each test draws a state, applies actions with the vectorised stepper and
with the scalar one (the same checks run on both), and asserts the cells,
the agent, the held object, hunger, the counts and the rule that fired.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from compodsl_grid import GridModel, GridState, compile_world
from compodsl_grid.dynamics import step_batch, step_one
from compodsl_grid.state import recount
from compodsl_grid.world import DOWN, DROP, LEFT, PICKUP, RIGHT, UP, GridError
from grid_helpers import add_rule, crafting_text, edit, kinds_at, load_text, picture

import compodsl

Stepper = Callable[[GridModel, GridState, int], int]


def _batch(model: GridModel, s: GridState, a: int) -> int:
    return int(step_batch(model, s, np.array([a]))[0])


STEPPERS = {"batch": _batch, "scalar": step_one}


@pytest.fixture(params=sorted(STEPPERS))
def step(request: pytest.FixtureRequest) -> Stepper:
    return STEPPERS[request.param]


def rule_name(model: GridModel, fired: int) -> str | None:
    return model.rules[fired].name if fired >= 0 else None


def consistent(model: GridModel, s: GridState) -> None:
    assert (s.counts == recount(model, s.cells, s.held)).all()


# ---- movement and blocking ------------------------------------------------------------
@pytest.mark.parametrize("blocker", ["T", "R"])
def test_trees_and_rocks_block_an_empty_handed_agent(model: GridModel, step: Stepper, blocker: str) -> None:
    s = picture(model, [".." + blocker], agent=(0, 1))
    assert step(model, s, RIGHT) == -1
    assert tuple(s.agent[0]) == (0, 1)
    assert kinds_at(model, s) == {(0, 2): {"T": "tree", "R": "rock"}[blocker]}


def test_the_wrong_tool_does_not_open_a_blocking_cell(model: GridModel, step: Stepper) -> None:
    s = picture(model, [".R", ".T"], agent=(0, 0), held="axe")
    assert step(model, s, RIGHT) == -1  # an axe does not break rock
    assert tuple(s.agent[0]) == (0, 0)
    s = picture(model, [".T"], agent=(0, 0), held="hammer")
    assert step(model, s, RIGHT) == -1  # a hammer does not chop trees
    assert tuple(s.agent[0]) == (0, 0)


def test_the_edge_of_the_grid_stops_the_agent(model: GridModel, step: Stepper) -> None:
    s = picture(model, [], agent=(0, 0))
    for a in (UP, LEFT):
        step(model, s, a)
        assert tuple(s.agent[0]) == (0, 0)
    s = picture(model, [], agent=(9, 9))
    for a in (DOWN, RIGHT):
        step(model, s, a)
        assert tuple(s.agent[0]) == (9, 9)


def test_non_blocking_objects_can_be_walked_over(model: GridModel, step: Stepper) -> None:
    s = picture(model, [".wsaHh"], agent=(0, 0))
    for col in range(1, 6):
        assert step(model, s, RIGHT) == -1
        assert tuple(s.agent[0]) == (0, col)
    assert len(kinds_at(model, s)) == 5  # nothing was changed on the way


# ---- pickup, carrying and drop -----------------------------------------------------------
@pytest.mark.parametrize("letter,kind", [("a", "axe"), ("h", "hammer"), ("s", "sticks")])
def test_pickup_takes_a_pickable_object_into_an_empty_hand(model: GridModel, step: Stepper, letter: str,
                                                           kind: str) -> None:
    s = picture(model, [letter], agent=(0, 0))
    step(model, s, PICKUP)
    assert model.kinds[s.held[0] - 1] == kind
    assert kinds_at(model, s) == {}
    consistent(model, s)
    assert s.counts[0, model.kind(kind)] == 1  # a carried object still counts


@pytest.mark.parametrize("letter", ["w", "b", "H"])
def test_pickup_ignores_objects_that_are_not_pickable(model: GridModel, step: Stepper, letter: str) -> None:
    s = picture(model, [letter], agent=(0, 0))
    step(model, s, PICKUP)
    assert s.held[0] == 0
    assert len(kinds_at(model, s)) == 1


def test_pickup_needs_an_empty_hand(model: GridModel, step: Stepper) -> None:
    s = picture(model, ["a"], agent=(0, 0), held="hammer")
    step(model, s, PICKUP)
    assert s.held[0] == model.kind("hammer")
    assert kinds_at(model, s) == {(0, 0): "axe"}


def test_the_held_object_moves_with_the_agent_and_drops_on_a_free_cell(model: GridModel, step: Stepper) -> None:
    s = picture(model, ["a"], agent=(0, 0))
    step(model, s, PICKUP)
    for a in (DOWN, DOWN, RIGHT):
        step(model, s, a)
    step(model, s, DROP)
    assert s.held[0] == 0
    assert kinds_at(model, s) == {(2, 1): "axe"}
    consistent(model, s)


def test_drop_only_onto_a_free_cell(model: GridModel, step: Stepper) -> None:
    s = picture(model, [".w"], agent=(0, 0), held="sticks")
    step(model, s, RIGHT)
    assert tuple(s.agent[0]) == (0, 1)
    step(model, s, DROP)
    assert s.held[0] == model.kind("sticks")  # the cell holds wheat: nothing dropped
    assert kinds_at(model, s) == {(0, 1): "wheat"}


def test_drop_with_an_empty_hand_does_nothing(model: GridModel, step: Stepper) -> None:
    s = picture(model, [], agent=(3, 3))
    step(model, s, DROP)
    assert kinds_at(model, s) == {} and s.held[0] == 0


# ---- transformations -----------------------------------------------------------------------
@pytest.mark.parametrize("letter,held,rule,after", [
    ("T", "axe", "axe_chops_tree", "sticks"),
    ("R", "hammer", "hammer_breaks_rock", None),
    ("s", "hammer", "hammer_builds_house", "house"),
    ("w", "axe", "axe_reaps_wheat", "bread"),
])
def test_entering_with_the_tool_transforms_the_object(model: GridModel, step: Stepper, letter: str, held: str,
                                                      rule: str, after: str | None) -> None:
    s = picture(model, ["." + letter], agent=(0, 0), held=held)
    before = s.counts[0].copy()
    assert rule_name(model, step(model, s, RIGHT)) == rule
    assert tuple(s.agent[0]) == (0, 1)  # the cell no longer blocks: the agent is in it
    assert kinds_at(model, s) == ({(0, 1): after} if after else {})
    assert s.held[0] == model.kind(held)  # tools are not used up
    consistent(model, s)
    change = s.counts[0].astype(int) - before
    assert change[model.kind({"T": "tree", "R": "rock", "s": "sticks", "w": "wheat"}[letter])] == -1
    if after:
        assert change[model.kind(after)] == 1


@pytest.mark.parametrize("held", [None, "axe", "hammer", "sticks"])
def test_bread_is_eaten_on_entering_whatever_is_held(model: GridModel, step: Stepper, held: str | None) -> None:
    s = picture(model, [".b"], agent=(0, 0), held=held)
    assert s.hunger[0] == 1.0
    assert rule_name(model, step(model, s, RIGHT)) == "agent_eats_bread"
    assert kinds_at(model, s) == {}
    assert s.hunger[0] == 0.0
    assert s.counts[0, model.kind("bread")] == 0


def test_a_rule_fires_on_entering_not_on_standing(model: GridModel, step: Stepper) -> None:
    s = picture(model, [".w"], agent=(0, 0))
    step(model, s, RIGHT)  # empty-handed onto wheat: nothing happens
    assert kinds_at(model, s) == {(0, 1): "wheat"}
    s.held[0] = model.kind("axe")
    step(model, s, PICKUP)
    step(model, s, DROP)
    assert kinds_at(model, s) == {(0, 1): "wheat"}  # standing on it with the axe: still wheat
    step(model, s, LEFT)
    assert rule_name(model, step(model, s, RIGHT)) == "axe_reaps_wheat"


# ---- rules are data: a spec edit changes the world ----------------------------------------
def test_a_new_object_and_rule_are_a_spec_edit(tmp_path: Path) -> None:
    text = add_rule(crafting_text(), "hammer_mines_iron",
                    "element iron = grid_object(color = rgb(0.3, 0.3, 0.3), pixel = 0, blocking = true)\n"
                    "rule hammer_mines_iron { enter = iron holding = hammer becomes = rock }")
    text = edit(text, "axe house }", "axe house iron }")
    model = compile_world(load_text(tmp_path, text))
    assert model.kinds[-1] == "iron" and model.blocking[model.kind("iron")]
    s = GridState.empty(model, 1)
    s.cells[0, 0, 1] = model.kind("iron")
    s.counts[:] = recount(model, s.cells, s.held)
    step_one(model, s, RIGHT)
    assert tuple(s.agent[0]) == (0, 0)  # iron blocks
    s.held[0] = model.kind("hammer")
    assert model.rules[step_one(model, s, RIGHT)].name == "hammer_mines_iron"
    # the iron became rock, which blocks, so the agent stays where it was
    assert tuple(s.agent[0]) == (0, 0) and s.cells[0, 0, 1] == model.kind("rock")


def test_a_rule_left_out_of_the_world_does_not_fire(tmp_path: Path) -> None:
    text = edit(crafting_text(), "    axe_chops_tree,\n", "")
    model = compile_world(load_text(tmp_path, text))
    s = GridState.empty(model, 1)
    s.cells[0, 0, 1] = model.kind("tree")
    s.held[0] = model.kind("axe")
    s.counts[:] = recount(model, s.cells, s.held)
    assert step_one(model, s, RIGHT) == -1
    assert tuple(s.agent[0]) == (0, 0)


def test_a_rule_naming_an_object_outside_the_scene_is_an_error_at_its_line(tmp_path: Path) -> None:
    text = edit(crafting_text(), "rule agent_eats_bread { enter = bread", "rule agent_eats_bread { enter = agent")
    with pytest.raises(GridError) as e:
        compile_world(load_text(tmp_path, text))
    d = e.value.diagnostics[0]
    assert d.code == "E609" and "`agent` is not an object kind" in d.message
    assert d.span is not None and "enter = agent" in text.splitlines()[d.span.line - 1]


def test_two_rules_for_the_same_cell_and_tool_are_refused(tmp_path: Path) -> None:
    text = add_rule(crafting_text(), "axe_burns_tree", "rule axe_burns_tree { enter = tree holding = axe removes = true }")
    with pytest.raises(GridError, match="both fire on entering `tree`"):
        compile_world(load_text(tmp_path, text))


def test_a_rule_that_both_transforms_and_removes_is_a_check_error(tmp_path: Path) -> None:
    text = edit(crafting_text(), "hammer removes = true }", "hammer removes = true becomes = house }")
    with pytest.raises(compodsl.CompoError, match="either `becomes` another object or `removes` it"):
        load_text(tmp_path, text)


def test_two_crafting_scenes_without_a_universe_to_choose_are_ambiguous(tmp_path: Path) -> None:
    text = edit(crafting_text(), "\nscene crafting", "\nscene small { world agent tree }\nscene crafting")
    with pytest.raises(GridError, match="several scenes hold a grid world"):
        compile_world(load_text(tmp_path, text))
