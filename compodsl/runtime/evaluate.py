"""Evaluation (runtime stage 4): every world, composed modules against the baselines.

Takes the trained bank's checkpoint, the worlds (training and held-out)
and the plan's evaluate block; returns, per world and method, the metric
on each seeded test position, averaged over an episode's last `last`
steps: `final_distance` is the fingertip's distance to the task's target
(Table 3.1), `object_distance` the task's own error, the same function as
the `task_distance()` cost (block to goal, Table 3.2; a drawer's distance
from its goal position along its slide; peg tip to the hole's bottom). Methods: `composed` (the trained modules of
the world's DoV values), `random` (the same architecture with untrained
weights), `wrong:<dov>=<value>` (the world's module of that DoV replaced by
another value's, e.g. the red task module driving arm4/black; not run on
worlds whose own value it is), and `expert` (the demonstrator, a reference
for what the metric can reach).

Test position i of evaluation seed s resets every world with the same seed,
so all worlds and methods see the same block layouts (Table 3.1's "test
position 1..4"); these seeds lie outside the range training episodes use.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from compodsl.runtime.collect import Setup, env_of, policy_of, program_of, stack_obs

TEST_SEED_BASE = 1_000_000_000  # episode_seed() stays below this


def test_seed(eval_seed: int, position: int, episode: int) -> int:
    return TEST_SEED_BASE + eval_seed * 10_000 + position * 100 + episode


@dataclass(frozen=True)
class EvalJob:
    setup: Setup
    world: str
    checkpoint: str
    random_seed: int
    methods: tuple[tuple[str, str, str | None, str | None], ...]  # label, kind, dov, value
    seeds: tuple[int, ...]
    positions: int
    episodes: int
    last: int
    expert: tuple[str, dict[str, Any]]
    metric: str = "final_distance"


def metric_of(metric: str, env: Any, program: Any) -> Callable[[], float]:
    """The per-step quantity a metric averages, read from the env's simulator."""
    sim, scene = env.sim, env.scene
    if metric == "object_distance":
        from compodsl import ir
        from compodsl.envs import COSTS, CostCompiler

        cc = CostCompiler(env.ctx, program.spec, dict(env.sources), {}, shaping=False)
        return COSTS["task_distance"](cc, ir.Call(fn="task_distance"))
    tip, target = scene.robot.fingertip, scene.task.target
    return lambda: float(np.linalg.norm(sim.site_position(tip) - sim.element_position(target)))


def evaluate_world(job: EvalJob) -> dict[str, Any]:
    """{"world", "values": {method: [metric per (seed, position, episode)]}, "keys": [...]}."""
    import torch

    from compodsl import registry
    from compodsl.runtime.experts import build_expert

    program = program_of(job.setup)
    world = program.world(job.world)
    keys = [(s, p, e) for s in job.seeds for p in range(job.positions) for e in range(job.episodes)]
    envs = [env_of(job.setup, job.world, i) for i in range(len(keys))]
    scene = envs[0].scene
    measures = [metric_of(job.metric, e, program) for e in envs]
    values: dict[str, list[float]] = {}
    for label, kind, dov, value in job.methods:
        if kind == "wrong" and dov is not None and world.value(dov) == value:
            continue  # the "wrong" module is this world's own
        if kind == "expert":
            k, raw = job.expert
            schema = registry.get(k)
            assert schema is not None
            experts = [build_expert(k, schema.schema.model_validate(raw), e.scene, e.sim) for e in envs]
            act_fn: Any = lambda obs, live, exs=experts: [exs[i].act() for i in live]  # noqa: E731
        else:
            if kind == "random":
                policy = program.policy(world, program.new_bank(job.random_seed))
                policy.eval()
            else:
                policy = policy_of(job.setup, job.world, job.checkpoint,
                                   (dov, value) if kind == "wrong" and dov and value else None)

            def act_fn(obs: list[dict[str, np.ndarray]], live: list[int], pol: Any = policy) -> list[np.ndarray]:
                with torch.no_grad():
                    return list(pol(stack_obs([obs[i] for i in live])).numpy())
        obs = [e.reset(seed=test_seed(*key))[0] for e, key in zip(envs, keys, strict=True)]
        if kind == "expert":
            for ex in experts:
                ex.reset()  # after the env's reset: an expert may read the episode's start state
        dists: list[list[float]] = [[] for _ in envs]
        live = list(range(len(envs)))
        for _ in range(scene.settings.horizon):
            if not live:
                break
            acts = act_fn(obs, live)
            still = []
            for a, i in zip(acts, live, strict=True):
                obs[i], _, terminated, truncated, _ = envs[i].step(np.asarray(a, dtype=np.float32))
                dists[i].append(measures[i]())
                if not (terminated or truncated):
                    still.append(i)
            live = still
        values[label] = [float(np.mean(d[-job.last:])) for d in dists]
    return {"world": job.world, "values": values, "keys": [list(k) for k in keys]}
