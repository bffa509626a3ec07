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
In a universe with `conditions = N`, test position i starts from the fixed
layout i (mod N), the layout training episodes of condition i start from,
as the authors' GPS fork tests on its training conditions' layouts.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from compodsl.runtime.collect import Setup, env_of, policy_of, program_of, stack_obs
from compodsl.runtime.experts import act_all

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
    program = program_of(job.setup)
    world = program.world(job.world)
    keys = [(s, p, e) for s in job.seeds for p in range(job.positions) for e in range(job.episodes)]
    envs = [env_of(job.setup, job.world, i) for i in range(len(keys))]
    measures = [metric_of(job.metric, e, program) for e in envs]
    values: dict[str, list[float]] = {}
    for method in job.methods:
        act = actor(job, program, world, envs, method)
        if act is None:
            continue
        dists = rollout(envs, act, [test_seed(*key) for key in keys], measures, [p for _, p, _ in keys])
        values[method[0]] = [float(np.mean(d[-job.last:])) for d in dists]
    return {"world": job.world, "values": values, "keys": [list(k) for k in keys]}


@dataclass
class Actor:
    """Acts for several envs in lockstep: an expert per env, or one batched policy call."""

    policy: Any = None
    experts: list[Any] | None = None

    def reset(self) -> None:
        for ex in self.experts or ():
            ex.reset()  # after the env's reset: an expert may read the episode's start state

    def __call__(self, obs: list[dict[str, np.ndarray]], live: list[int]) -> list[np.ndarray]:
        if self.experts is not None:
            return act_all([self.experts[i] for i in live])
        with self._no_grad():
            return list(self.policy(stack_obs([obs[i] for i in live])).numpy())

    def __post_init__(self) -> None:
        import torch  # once per actor, not per step (torch stays out of the module's import)

        self._no_grad = torch.no_grad


def actor(job: EvalJob, program: Any, world: Any, envs: list[Any],
          method: tuple[str, str, str | None, str | None]) -> Actor | None:
    """What acts for a method (label, kind, dov, value) in these envs; None for a
    `wrong` module that is the world's own."""
    from compodsl import registry
    from compodsl.runtime.experts import build_expert

    _, kind, dov, value = method
    if kind == "wrong" and dov is not None and world.value(dov) == value:
        return None
    if kind == "expert":
        k, raw = job.expert
        schema = registry.get(k)
        assert schema is not None
        return Actor(experts=[build_expert(k, schema.schema.model_validate(raw), e.scene, e.sim) for e in envs])
    if kind == "random":
        policy = program.policy(world, program.new_bank(job.random_seed))
        policy.eval()
        return Actor(policy=policy)
    return Actor(policy=policy_of(job.setup, job.world, job.checkpoint,
                                  (dov, value) if kind == "wrong" and dov and value else None))


def rollout(envs: list[Any], act: Actor, seeds: list[int], measures: list[Callable[[], float]] | None = None,
            conditions: list[int] | None = None) -> list[list[float]]:
    """Episodes in lockstep from these reset seeds (and, in a universe with
    `conditions`, these layouts: test position i is layout i); each env's
    measure after every step."""
    options = [None] * len(envs) if conditions is None else [{"condition": c} for c in conditions]
    obs = [e.reset(seed=s, options=o)[0] for e, s, o in zip(envs, seeds, options, strict=True)]
    act.reset()
    values: list[list[float]] = [[] for _ in envs]
    live = list(range(len(envs)))
    for _ in range(envs[0].scene.settings.horizon):
        if not live:
            break
        still = []
        for a, i in zip(act(obs, live), live, strict=True):
            obs[i], _, terminated, truncated, _ = envs[i].step(np.asarray(a, dtype=np.float32))
            if measures is not None:
                values[i].append(measures[i]())
            if not (terminated or truncated):
                still.append(i)
        live = still
    return values
