"""The manipulation experts and the `object_distance` metric on
specs/modular/manipulation.compo.

The drawer expert must bring every drawer world's drawer to within a few
centimetres of its goal (the slide task's own tolerance is 0.05 m; on
pybullet the 5-link arm's pull overshoots by up to ~0.09 m); the push
expert must not knock the block away from its goal and must bring it most of
the way on average. `object_distance` is
the task's own error, the same number as the `task_distance()` cost. The peg expert (a first
version) ends near the slot's bottom on visual_manipulation's arm4.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

import compodsl
from compodsl.runtime.evaluate import metric_of
from compodsl.runtime.experts import build_expert
from compodsl.runtime.plan import make_plan

os.environ.setdefault("MUJOCO_GL", "egl")  # visual_manipulation renders its camera every step

SPEC = "specs/modular/manipulation.compo"
BOUND = {"mujoco": 0.06, "pybullet": 0.1}


@pytest.fixture(scope="module")
def program() -> compodsl.program.Program:
    return compodsl.compile(SPEC)


def _episode(program: compodsl.program.Program, world: str, backend: str, seed: int) -> tuple[list[float], float]:
    """Task errors of one expert episode (from the env's cost terms) and the metric's own reading at its end."""
    plan = make_plan(program, "quick")
    choice = plan.expert_for(program, program.world(world))
    env = program.make_env(world, backend)
    try:
        env.reset(seed=seed)
        expert = build_expert(choice.kind, choice.params, env.scene, env.sim)
        expert.reset()
        measure = metric_of("object_distance", env, program)
        errors = []
        for _ in range(env.scene.settings.horizon):
            _, _, _, _, info = env.step(expert.act().astype(np.float32))
            errors.append(info["cost"]["task"])
        return errors, measure()
    finally:
        env.close()


@pytest.mark.parametrize("backend", ["mujoco", "pybullet"])
def test_drawer_expert_solves_every_drawer_world(program: compodsl.program.Program, backend: str) -> None:
    worlds = [w.name for w in program.worlds if w.value("task") != "block"]
    assert len(worlds) == 6
    for world in worlds:
        for seed in (11, 12):
            errors, _ = _episode(program, world, backend, seed)
            assert errors[0] == pytest.approx(0.3, abs=1e-6)  # the drawer starts 0.3 m from its goal
            assert np.mean(errors[-5:]) <= BOUND[backend], (world, seed, errors[-5:])


def test_push_expert_does_not_knock_the_block_away(program: compodsl.program.Program) -> None:
    for seed in (11, 12, 13):
        errors, _ = _episode(program, "arm4/block", "mujoco", seed)
        assert np.mean(errors[-5:]) < errors[0], (seed, errors[0], errors[-5:])


#: Mean final block error over arm3/block and arm4/block, seeds 11-18 (start 0.51 m). The
#: expert that pushed towards the goal from behind the block's centre ended at 0.325 (mujoco)
#: and 0.274 (pybullet); the centre-line pusher at 0.208 and 0.135 (docs/results/chapter3.md).
PUSH_BOUND = {"mujoco": 0.25, "pybullet": 0.2}


@pytest.mark.parametrize("backend", ["mujoco", "pybullet"])
def test_push_expert_brings_blocks_most_of_the_way(program: compodsl.program.Program, backend: str) -> None:
    finals, starts = [], []
    for world in ("arm3/block", "arm4/block"):
        for seed in range(11, 19):
            errors, _ = _episode(program, world, backend, seed)
            starts.append(errors[0])
            finals.append(float(np.mean(errors[-5:])))
    assert np.mean(starts) == pytest.approx(0.507, abs=0.005)
    assert np.mean(finals) <= PUSH_BOUND[backend], finals


def test_object_distance_is_the_task_error(program: compodsl.program.Program) -> None:
    errors, measured = _episode(program, "arm3/horizontal", "mujoco", 11)
    assert measured == pytest.approx(errors[-1], abs=1e-9)
    errors, measured = _episode(program, "arm5/block", "mujoco", 11)
    assert measured == pytest.approx(errors[-1], abs=1e-9)


def test_peg_expert_brings_the_peg_to_the_slot() -> None:
    """A first version (docs/results/chapter3.md (Part 2)): on arm4 it inserts on about half the
    seeds; here only that it ends far nearer the slot's bottom than it starts, with the
    peg's tip, not the fingertip, measured."""
    program = compodsl.compile("specs/modular/visual_manipulation.compo")
    plan = make_plan(program, "quick")
    choice = plan.expert_for(program, program.world("arm4/peg"))
    assert choice.kind == "peg_insertion"
    env = program.make_env("arm4/peg", "mujoco")
    try:
        for seed in (1000, 1001):
            env.reset(seed=seed)
            expert = build_expert(choice.kind, choice.params, env.scene, env.sim)
            expert.reset()
            assert expert.tip.endswith("/tip") and expert.tip != env.scene.robot.fingertip
            errors = [env.step(expert.act().astype(np.float32))[4]["cost"]["task"] for _ in range(100)]
            assert np.mean(errors[-5:]) < 0.1 < 1.0 < errors[0], (seed, errors[0], errors[-5:])
    finally:
        env.close()
