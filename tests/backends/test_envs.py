"""Every world of every shipped Chapter 3 spec is a valid Gymnasium env on both backends."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from backend_cases import BACKENDS, REACH_COLORS, chapter3_worlds, env_for, load
from gymnasium.utils.env_checker import check_env

import compodsl
from compodsl.envs import make_env, make_multi_env

WORLDS = chapter3_worlds()


def test_chapter3_specs_are_discovered() -> None:
    files = {f for f, _ in WORLDS}
    assert REACH_COLORS in files
    assert len(WORLDS) >= 12


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("spec_file,world", WORLDS, ids=[f"{f.rsplit('/', 1)[-1]}:{w}" for f, w in WORLDS])
def test_check_env(spec_file: str, world: str, backend: str) -> None:
    env = env_for(spec_file, world, backend)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's advice on unbounded / asymmetric boxes
        check_env(env, skip_render_check=True)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8


@pytest.mark.parametrize("backend", BACKENDS)
def test_reset_is_deterministic_and_seed_dependent(backend: str) -> None:
    env = env_for(REACH_COLORS, "arm3/red", backend)
    a, ia = env.reset(seed=7)
    b, ib = env.reset(seed=7)
    c, ic = env.reset(seed=8)
    assert ia["positions"] == ib["positions"] != ic["positions"]
    assert all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("backend", BACKENDS)
def test_spaces_reward_and_horizon(backend: str) -> None:
    env = env_for(REACH_COLORS, "arm4/black", backend)
    assert env.action_space.shape == (4,)
    assert float(env.action_space.high[0]) == 2.0
    assert set(env.observation_space.spaces) == {"qpos", "qvel", "ee", "ee_vel", "image"}
    assert env.observation_space["image"].shape == (64, 80, 3)
    assert env.groups == {"intrinsic": ["qpos", "qvel"], "extrinsic": ["ee", "ee_vel", "image"]}
    obs, _ = env.reset(seed=0)
    action = np.full(4, 5.0, dtype=np.float32)  # clipped to the torque limit 2
    truncated = False
    steps = 0
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        assert not terminated
    assert steps == 100  # horizon = 100 control steps
    # reward = -(distance to the black block + 0.1 * sum of squared torques)
    target = env.sim.element_position("black_block")
    dist = float(np.linalg.norm(obs["ee"] - target))
    assert info["cost"]["effort"] == pytest.approx(0.1 * 4 * 2.0**2)
    assert info["cost"]["distance"] == pytest.approx(dist, abs=1e-5)
    assert reward == pytest.approx(-(info["cost"]["distance"] + info["cost"]["effort"]))
    assert info["cost_intrinsic"] == pytest.approx(info["cost"]["effort"])


@pytest.mark.parametrize("backend", BACKENDS)
def test_simulator_fault_truncates_with_a_flag_not_a_crash(backend: str) -> None:
    env = env_for(REACH_COLORS, "arm3/green", backend)
    env.reset(seed=0)
    env.sim.set_joint_positions([np.nan, 0.0, 0.0])
    with pytest.warns(RuntimeWarning, match="truncated"):
        obs, reward, terminated, truncated, info = env.step(np.zeros(3, dtype=np.float32))
    assert truncated and "sim_fault" in info
    assert np.isfinite(reward)
    assert env.observation_space.contains(obs)
    env.reset(seed=0)  # the env recovers on reset
    obs, *_ = env.step(np.zeros(3, dtype=np.float32))
    assert np.isfinite(obs["qpos"]).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_nan_action_is_replaced_and_reported(backend: str) -> None:
    env = env_for(REACH_COLORS, "arm3/green", backend)
    env.reset(seed=0)
    _, _, _, truncated, info = env.step(np.array([np.nan, 0.0, 1.0], dtype=np.float32))
    assert "action_fault" in info and not truncated


def side_by_side(multi: Any, singles: list[Any], seed: int, steps: int, scale: float,
                 rng_seed: int) -> Iterator[tuple[int, tuple[Any, Any, Any], tuple[Any, Any, Any]]]:
    """Step a MultiWorldEnv and each of its worlds' single envs with the same random
    actions (world i reset with seed + i in both); yield, per step and world, the
    world index, the multi-world (obs, reward, truncated) and the single env's."""
    multi.reset(seed=seed)
    for i, e in enumerate(singles):
        e.reset(seed=seed + i)
    rng = np.random.default_rng(rng_seed)
    for _ in range(steps):
        acts = [rng.uniform(-scale, scale, e.action_space.shape).astype(np.float32) for e in singles]
        obs, rew, _, truncated, _ = multi.step(acts)
        for i, e in enumerate(singles):
            o, r, _, tr, _ = e.step(acts[i])
            yield i, (obs[i], rew[i], truncated[i]), (o, r, tr)


@pytest.mark.parametrize("backend", BACKENDS)
def test_multi_world_stepping_equals_single_envs(backend: str) -> None:
    """Worlds of different robots (3 and 4 joints) in one MultiWorldEnv: each
    world's observations and reward equal those of its own single env."""
    spec = load("specs/modular/reach_positions.compo")
    worlds = ["arm3/red", "arm4/green", "arm3/black", "arm3s/yellow", "arm4/red"]
    multi = make_multi_env(spec, worlds, backend)
    assert len(multi.groups) == 2  # 3-joint and 4-joint robots
    assert multi.segments[0].batch.joints.joined  # angles and velocities written with one assignment
    singles = [make_multi_env(spec, [w], backend).envs[0] for w in worlds]
    for _, (obs, rew, truncated), (o, r, tr) in side_by_side(multi, singles, seed=3, steps=5, scale=3, rng_seed=0):
        assert set(obs) == set(o)
        for k in o:
            np.testing.assert_allclose(obs[k], o[k], rtol=1e-6, atol=1e-6, err_msg=k)
        assert rew == pytest.approx(r, rel=1e-5, abs=1e-6)
        assert truncated == tr
    multi.close()


def test_multi_world_truncates_each_world_at_its_own_horizon() -> None:
    """A world reset part-way through is truncated a horizon after its reset,
    the others a horizon after theirs: the flags equal each single env's at
    every step, and the shared all-False flags cannot be written by mistake."""
    spec = load("specs/modular/reach_positions.compo")
    worlds = ["arm3/red", "arm4/green", "arm3s/yellow"]
    multi = make_multi_env(spec, worlds, "mujoco")
    singles = [make_multi_env(spec, [w], "mujoco").envs[0] for w in worlds]
    multi.reset(seed=0)
    for i, e in enumerate(singles):
        e.reset(seed=i)
    acts = [np.zeros(e.action_space.shape, dtype=np.float32) for e in singles]
    seen = []
    for t in range(1, 231):
        if t == 41:  # world 1 starts a new episode 40 steps in
            multi.reset_world(1, seed=7)
            singles[1].reset(seed=7)
        _, _, terminated, truncated, _ = multi.step(acts)
        flags = [e.step(acts[i])[3] for i, e in enumerate(singles)]
        assert list(truncated) == flags, t
        assert not terminated.any()
        for i in np.nonzero(truncated)[0].tolist():
            seen.append((t, i))
            multi.reset_world(i, seed=t)
            singles[i].reset(seed=t)
    assert seen == [(100, 0), (100, 2), (140, 1), (200, 0), (200, 2)]
    with pytest.raises(ValueError, match="read-only"):
        terminated[0] = True
    multi.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_multi_world_fault_truncates_only_that_world(backend: str) -> None:
    multi = make_multi_env(load("specs/modular/reach_positions.compo"), ["arm3/red", "arm3/green", "arm3/black"], backend)
    multi.reset(seed=0)
    multi.envs[1].sim.set_joint_positions([np.nan, 0.0, 0.0])
    with pytest.warns(RuntimeWarning, match="arm3/green"):
        _, reward, _, truncated, info = multi.step([np.zeros(3, dtype=np.float32)] * 3)
    assert list(truncated) == [False, True, False] and set(info["faults"]) == {1}
    assert np.isfinite(reward).all()
    multi.reset_world(1, seed=0)
    _, _, _, truncated, info = multi.step([np.zeros(3, dtype=np.float32)] * 3)
    assert not truncated.any() and not info["faults"]
    multi.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_observations_are_fresh_arrays_and_live_state_is_current(backend: str) -> None:
    """A kept observation is never overwritten by later steps (collection stores
    them), and the sim's live arrays equal its queries after every step."""
    env = env_for("specs/modular/reach_positions.compo", "arm4/green", backend)
    obs, _ = env.reset(seed=1)
    kept = {k: v.copy() for k, v in obs.items()}
    rng = np.random.default_rng(1)
    tip = env.scene.robot.fingertip  # type: ignore[union-attr]
    for _ in range(4):
        new, *_ = env.step(rng.uniform(-2, 2, 4).astype(np.float32))
        for kind, read in (("joint_positions", env.sim.qpos), ("joint_velocities", env.sim.qvel),
                           ("site_position", lambda: env.sim.site_position(tip)),
                           ("site_velocity", lambda: env.sim.site_velocity(tip))):
            live = env.sim.live(kind, tip)  # type: ignore[attr-defined]
            assert live is not None
            # 1e-6: PyBullet's link reads are float32-precise, the live fingertip is planar kinematics in float64
            np.testing.assert_allclose(live, read(), rtol=0, atol=1e-6, err_msg=kind)
        np.testing.assert_allclose(new["ee"], env.sim.site_position(tip), atol=1e-6)
    for k in obs:
        assert np.array_equal(obs[k], kept[k]), k


@pytest.mark.parametrize("backend", BACKENDS)
def test_multi_world_general_costs_equal_single_envs(backend: str) -> None:
    """Costs that are not plain distances (`task_distance`) go through each
    world's own closures on the batch's values; the single env is unaffected."""
    spec = load("specs/modular/visual_manipulation.compo")
    worlds = ["arm3/peg", "arm4/push"]
    multi = make_multi_env(spec, worlds, backend)
    singles = [make_multi_env(spec, [w], backend).envs[0] for w in worlds]
    for _, (obs, rew, _), (o, r, _) in side_by_side(multi, singles, seed=2, steps=4, scale=1, rng_seed=3):
        assert rew == pytest.approx(r, rel=1e-5, abs=1e-6)
        for k in o:
            if o[k].dtype != np.uint8:
                np.testing.assert_allclose(obs[k], o[k], rtol=1e-6, atol=1e-6, err_msg=k)
    own = multi.envs[0]
    o, r, *_ = own.step(np.zeros(own.action_space.shape, dtype=np.float32))
    assert np.isfinite(r)
    multi.close()


def test_multi_world_env_over_both_backends_equals_single_envs() -> None:
    """Worlds of both backends in one MultiWorldEnv: each backend's rows are one
    range stepped by its own batch stepper, and every world still equals its single env."""
    from compodsl.envs import MultiWorldEnv, make_env

    spec = load("specs/modular/reach_positions.compo")
    cases = [("arm3/red", "pybullet"), ("arm4/green", "mujoco"), ("arm3s/black", "mujoco"), ("arm4/red", "pybullet")]
    multi = MultiWorldEnv([make_env(spec, w, b) for w, b in cases])
    assert len(multi.segments) == 2 and {len(s.envs) for s in multi.segments} == {2}
    assert all(s.batch.joints.joined for s in multi.segments)  # each backend's rows of the one joint buffer
    singles = [make_env(spec, w, b) for w, b in cases]
    for i, (obs, rew, _), (o, r, _) in side_by_side(multi, singles, seed=4, steps=4, scale=3, rng_seed=4):
        for k in o:
            np.testing.assert_allclose(obs[k], o[k], rtol=1e-6, atol=1e-6, err_msg=f"{cases[i]} {k}")
        assert rew == pytest.approx(r, rel=1e-5, abs=1e-6)
    multi.close()
    for e in singles:
        e.close()


@pytest.mark.parametrize("rows, width", [(5, 4), (5, 2), (40, 4)])
def test_planned_costs_equal_the_hand_computation(rows: int, width: int) -> None:
    """The batched costs, w * |a - b| and w * ctrl . ctrl, against numpy's norms:
    controls squared in place (as wide as the distances' vectors or wider) or
    copied in (narrower), rewards in world order through the folded product
    (few rows) or an indexed read (many), over two steps on reused buffers."""
    from compodsl.envs import _PlannedCosts

    rng = np.random.default_rng(rows + width)
    arrays = {k: rng.normal(size=(rows, 3)) for k in ("tip", "goal", "box")}
    plan = [(1.0, "tip", "goal"), (0.1, "", ""), (0.5, "box", "goal"), (0.2, "", "")]
    order = rng.permutation(rows)  # world -> row
    costs = _PlannedCosts(plan, arrays, rows, width, order)
    assert (costs.order is None) == (rows <= _PlannedCosts.FOLD_ROWS)  # folded, or read by index
    in_place = costs.controls is not None and costs.controls.flags.c_contiguous
    assert in_place == (width >= 3)
    ctrl = costs.controls if in_place else np.zeros((rows, width))
    assert ctrl is not None
    costs.square(ctrl)
    for _ in range(2):
        for a in arrays.values():
            a[:] = rng.normal(size=a.shape)
        ctrl[:] = rng.normal(size=ctrl.shape)
        effort = (ctrl ** 2).sum(axis=1)
        by_row = -(np.linalg.norm(arrays["tip"] - arrays["goal"], axis=1) + 0.1 * effort
                   + 0.5 * np.linalg.norm(arrays["box"] - arrays["goal"], axis=1) + 0.2 * effort)
        np.testing.assert_allclose(costs.rewards(), by_row[order], rtol=1e-12)


CONDITIONS_SPEC = """compodsl 1
robot arm2 = planar_arm(links = [0.6, 0.6])
robot arm3 = planar_arm(links = [0.4, 0.4, 0.4])
element ground = floor(size = [4, 4])
element red_block = block(size = 0.1, place = uniform(x = [-1, 1], y = [0.2, 1]))
element black_block = block(size = 0.1, place = uniform(x = [-1, 1], y = [0.2, 1]))
scene blocks { ground red_block black_block gravity = 0 }
observation state {
  intrinsic qpos = joint_positions()
  extrinsic ee = fingertip_position()
}
dov robot { arm2 arm3 }
dov task { red = reach(red_block)  black = reach(black_block) }
universe grid = robot * task {
  scene = blocks
  observe = state
  horizon = 10
  conditions = 3
  holdout arm3/black
}
"""


@pytest.mark.parametrize("backend", BACKENDS)
def test_conditions_are_fixed_layouts_shared_by_every_world(backend: str, tmp_path: Any) -> None:
    """`conditions = N`: condition k is one layout whatever the seed or the world (the
    held-out one included), k is taken mod N, and without one the seed picks it."""
    path = tmp_path / "grid.compo"
    path.write_text(CONDITIONS_SPEC)
    spec = compodsl.load(path)
    envs = {w: make_env(spec, w, backend) for w in ("arm2/red", "arm3/red", "arm3/black")}
    layouts = [envs["arm2/red"].reset(seed=s, options={"condition": k})[1] for k, s in ((0, 1), (1, 1), (2, 1))]
    assert [i["condition"] for i in layouts] == [0, 1, 2]
    assert len({tuple(i["positions"]["red_block"]) for i in layouts}) == 3  # three different layouts
    for k in range(3):
        for world, env in envs.items():
            for seed in (5, 99):
                info = env.reset(seed=seed, options={"condition": k + 3})[1]  # k + N is k
                assert info["condition"] == k
                assert info["positions"] == layouts[k]["positions"], (world, seed, k)
                assert np.allclose(env.sim.element_position("red_block")[:2], layouts[k]["positions"]["red_block"][:2])
    drawn = [envs["arm3/black"].reset(seed=s)[1]["condition"] for s in range(40)]
    assert set(drawn) == {0, 1, 2}  # no condition given: the episode seed draws one
    assert drawn == [envs["arm3/black"].reset(seed=s)[1]["condition"] for s in range(40)]


def test_without_conditions_the_condition_option_is_ignored() -> None:
    env = env_for(REACH_COLORS, "arm3/red", "mujoco")
    a = env.reset(seed=3, options={"condition": 0})[1]
    b = env.reset(seed=4, options={"condition": 0})[1]
    assert a["condition"] is None and a["positions"] != b["positions"]
