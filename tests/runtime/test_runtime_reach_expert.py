"""The reach expert as the shipped specs configure it (their `train` block's
gain) reaches every reachable target on both backends, and holds there.

The policy imitates this expert, so its stiffness is what the policy's
final distance is measured against (docs/results/chapter3.md)."""

from __future__ import annotations

import os

import pytest
from reach_helpers import expert_episode

import compodsl
from compodsl import registry
from compodsl.runtime.experts import build_expert
from compodsl.runtime.plan import make_plan

os.environ.setdefault("MUJOCO_GL", "egl")  # reach_colors renders its camera every step

SPECS = ["specs/modular/reach_positions.compo", "specs/modular/reach_colors.compo"]
TOLERANCE = 0.03


@pytest.mark.parametrize("backend", ["mujoco", "pybullet"])
@pytest.mark.parametrize("spec", SPECS)
def test_spec_expert_reaches_and_holds(spec: str, backend: str) -> None:
    program = compodsl.compile(spec)
    plan = make_plan(program, "full")
    kind, raw = plan.expert_for(program, program.holdout_worlds()[0]).as_job()
    schema = registry.get(kind)
    assert schema is not None
    params = schema.schema.model_validate(raw)
    assert params.gain > 8.0  # the stiff expert the specs ship (gain 8 is covered by test_runtime_experts)
    for world in (program.world("arm3/red"), program.world("arm4/black")):
        env = program.make_env(world, backend)
        expert = build_expert(kind, params, env.scene, env.sim)
        for seed in range(3):
            dists, gap = expert_episode(env, expert, 200 + seed)
            # reached before its last 10 steps, and still there over them (the damped arms swing round to
            # a target behind them, 2.1 m away, in about 80 of the 100 steps)
            assert min(dists[:-10]) <= gap + TOLERANCE, (world.name, seed, dists[::10])
            assert max(dists[-10:]) <= gap + TOLERANCE, (world.name, seed, dists[-10:])
        env.close()
