"""Vectorised stepping equals single-env stepping; layouts; rendering; the Gymnasium env."""

from __future__ import annotations

import numpy as np
import pytest
from compodsl_grid import GridBackend, GridEnv, GridModel, VectorGrid, render
from compodsl_grid.dynamics import step_one
from compodsl_grid.state import all_reachable, recount, reset_state
from compodsl_grid.world import PICKUP, RIGHT
from grid_helpers import picture
from gymnasium.utils.env_checker import check_env

from compodsl import ir
from compodsl.sequences import TaskProgram


def test_vectorised_stepping_equals_single_env_stepping(model: GridModel) -> None:
    n, steps = 64, 200
    seeds = list(range(100, 100 + n))
    vec = VectorGrid(model, n)
    vec.reset(seeds)
    singles = [GridEnv(model) for _ in range(n)]
    for env, seed in zip(singles, seeds, strict=True):
        env.reset(seed=seed)
    for b, env in enumerate(singles):  # the same seed gives the same world
        assert (env.state.cells[0] == vec.state.cells[b]).all()
        assert (env.state.agent[0] == vec.state.agent[b]).all()
    rng = np.random.default_rng(0)
    fired_any = 0
    for _ in range(steps):
        actions = rng.integers(0, 6, size=n)
        images, fired = vec.step(actions)
        for b, env in enumerate(singles):
            obs, _, _, _, info = env.step(int(actions[b]))
            assert (obs == images[b]).all()
            assert info["rule"] == (model.rules[fired[b]].name if fired[b] >= 0 else None)
        fired_any += int((fired >= 0).sum())
    s = vec.state
    for b, env in enumerate(singles):
        e = env.state
        assert (e.cells[0] == s.cells[b]).all() and (e.agent[0] == s.agent[b]).all()
        assert e.held[0] == s.held[b] and e.hunger[0] == s.hunger[b] and (e.counts[0] == s.counts[b]).all()
    assert (s.counts == recount(model, s.cells, s.held)).all()
    assert fired_any > 20  # random play does exercise the rules


def test_resets_place_15_to_24_objects_with_at_least_one_of_each(model: GridModel) -> None:
    totals = []
    for seed in range(300):
        s = reset_state(model, [np.random.default_rng(seed)])
        counts = s.counts[0, 1:]
        assert (counts >= 1).all(), dict(zip(model.kinds, counts, strict=True))
        totals.append(int(counts.sum()))
        agent = (int(s.agent[0, 0]), int(s.agent[0, 1]))
        assert s.cells[0][agent] == 0  # the agent starts on a free cell
        assert all_reachable(model, s.cells[0], agent)
    assert min(totals) == 15 and max(totals) == 24


def test_task_needs_raise_the_minimum_counts(model: GridModel) -> None:
    need = np.zeros(model.n_kinds + 1, np.int64)
    need[model.kind("sticks")] = 5
    s = reset_state(model, [np.random.default_rng(3)], need)
    assert s.counts[0, model.kind("sticks")] >= 5


def test_layouts_are_seeded(model: GridModel) -> None:
    a = reset_state(model, [np.random.default_rng(7)])
    b = reset_state(model, [np.random.default_rng(7)])
    c = reset_state(model, [np.random.default_rng(8)])
    assert (a.cells == b.cells).all() and (a.agent == b.agent).all()
    assert not (a.cells == c.cells).all()


def test_rendering_is_33x30x3_with_sprites_and_a_status_row(model: GridModel) -> None:
    s = picture(model, [".a", "", "..T"], agent=(0, 0))
    img = render(model, s)[0]
    assert img.shape == (33, 30, 3) and img.dtype == np.uint8
    tree = model.kind("tree")
    tree_rgb = (np.array([0.133, 0.522, 0.133]) * 255).astype(np.uint8)
    pr, pc = divmod(3, 3)  # the tree's sprite pixel (`pixel = 3`)
    assert (img[2 * 3 + pr, 2 * 3 + pc] == tree_rgb).all()
    assert (img[2 * 3 + 2, 2 * 3 + 2] == int(0.1 * 255)).all()  # the grey of an occupied cell
    assert model.blocking[tree]
    assert (img[9, 9] == 0).all()  # an empty cell is black
    # status row (rows 30..32): hunger in the red channel of the first cell; no object held
    assert (img[30:, 0:3, 0] == 255).all() and (img[30:, 0:3, 1:] == 0).all()
    assert (img[30:, 3:6] == 0).all()
    step_one(model, s, RIGHT)
    step_one(model, s, PICKUP)
    img = render(model, s)[0]
    assert (img[30:, 3:6] == 255).all()  # holding: the second status cell is white
    assert (img[0:3, 3:6] > 0).any() and (img[0:3, 0:3] == 0).all()  # agent and axe drawn at (0, 1)


def test_the_single_env_passes_gymnasiums_checker(spec: ir.Spec, program: TaskProgram) -> None:
    env = GridBackend().make_env(spec, task=(program.skills["eat_bread"],))
    check_env(env, skip_render_check=False)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.action_space.n == 6
    assert set(info["counts"]) == set(GridBackend().compile(spec).kinds)


def test_the_env_rewards_each_skill_and_terminates_when_the_task_is_done(model: GridModel,
                                                                          program: TaskProgram) -> None:
    env = GridEnv(model, task=(program.skills["eat_bread"], program.skills["eat_bread"]), horizon=50)
    env.reset(seed=0)
    env.state = picture(model, [".bb"], agent=(0, 0))
    env._skill_start = env.state.counts[0].copy()
    _, r1, term1, _, _ = env.step(RIGHT)
    _, r2, term2, trunc2, _ = env.step(RIGHT)
    assert (r1, term1) == (1.0, False) and (r2, term2, trunc2) == (1.0, True, False)


def test_the_env_truncates_at_its_horizon(model: GridModel) -> None:
    env = GridEnv(model, horizon=3)
    env.reset(seed=1)
    flags = [env.step(4)[3] for _ in range(3)]
    assert flags == [False, False, True]


def test_the_backend_plugin_is_discovered(spec: ir.Spec) -> None:
    from compodsl.backend import get_backend

    b = get_backend("grid")
    assert b.name == "grid" and b.capabilities.supports("grid_object")
    with pytest.raises(Exception, match="crafting worlds only"):
        b.build(None)
