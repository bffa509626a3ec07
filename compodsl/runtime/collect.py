"""Data collection (runtime stage 2): expert and DAgger rollouts of the training worlds.

Takes a `RunPlan`, the training worlds and (for DAgger rounds) the folder
of the policy checkpoint to roll out; returns per world the observations
the policy will see and the expert's action at each of them (the label).

Round 0 executes the expert with Gaussian noise on its torques (`noise` x
half the actuator range); DAgger round r >= 1 executes the policy trained
after round r-1 (with the same noise) and relabels every visited state with
the expert (the supervised phase of guided policy search, §3.4.1). Every
episode's reset seed is derived from (seed, round, world, episode), so the
data do not depend on how jobs are spread over workers.

Jobs go through an `Executor`: `LocalExecutor` runs them inline or in a
local process pool; a distributed executor only has to implement `map`.
Jobs and results are plain data (strings, numbers, numpy arrays).
"""

from __future__ import annotations

import atexit
import concurrent.futures as cf
import multiprocessing as mp
import os
import threading
import time
import zlib
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import numpy as np

J = TypeVar("J")
R = TypeVar("R")


class Executor(Protocol):
    """Runs independent jobs; `done(i, result)` is called as each finishes (for progress)."""

    def map(self, fn: Callable[[J], R], jobs: Sequence[J], done: Callable[[int, R], None] | None = None) -> list[R]: ...
    def close(self) -> None: ...


class LocalExecutor:
    """Inline (`workers <= 1`) or a local pool of spawned processes, kept for the whole run."""

    def __init__(self, workers: int = 1) -> None:
        self.workers = workers
        self._pool: cf.ProcessPoolExecutor | None = None

    def map(self, fn: Callable[[J], R], jobs: Sequence[J], done: Callable[[int, R], None] | None = None) -> list[R]:
        if self.workers <= 1 or len(jobs) <= 1:
            out = []
            for i, job in enumerate(jobs):
                out.append(fn(job))
                if done:
                    done(i, out[-1])
            return out
        if self._pool is None:  # spawn: a forked torch/OpenMP runtime can deadlock
            self._pool = cf.ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                                initializer=_init_worker)
        futures = {self._pool.submit(fn, job): i for i, job in enumerate(jobs)}
        results: dict[int, R] = {}
        for f in cf.as_completed(futures):
            i = futures[f]
            results[i] = f.result()
            if done:
                done(i, results[i])
        return [results[i] for i in range(len(jobs))]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)
    exit_with_parent_thread()


def exit_with_parent_thread() -> None:
    """In a spawned worker: a thread that ends the process when its parent is gone."""
    parent = mp.parent_process()
    assert parent is not None and parent.pid is not None  # a spawned worker
    threading.Thread(target=_exit_with_parent, args=(parent.pid,), daemon=True, name="exit-with-parent").start()


def _exit_with_parent(parent: int) -> None:
    """A worker outlives a run killed without a chance to shut its pool down (SIGTERM, SIGKILL):
    re-parented, it waited on its queue for ever, holding its memory (session 22). It exits
    when its parent is gone. The parent's pid is the one the worker was spawned by, not
    `os.getppid()` at the end of its start-up: a run killed while a worker still imported
    torch had re-parented it by then, and it waited for ever on the new parent."""
    while os.getppid() == parent:
        time.sleep(0.5)
    os._exit(1)


def episode_seed(seed: int, *parts: object) -> int:
    """A reset seed from the run seed and the episode's coordinates (never the test seeds' range)."""
    return (seed * 1_000_003 + zlib.crc32("/".join(map(str, parts)).encode())) % 1_000_000_000


# ---- per-process state: a worker compiles the spec and builds each world once --------------
@dataclass(frozen=True)
class Setup:
    spec: str
    universe: str | None
    backend: str


_PROGRAMS: dict[tuple[str, str | None], Any] = {}
_ENVS: OrderedDict[tuple[str, str | None, str, str, int], Any] = OrderedDict()
#: envs a process keeps, other worlds' least recently used closed first (a world's own
#: are never closed for it, so one job may exceed the cap). Jobs come world by world,
#: so a few worlds' lockstep envs are reused; an image env holds 20-30 MB (model,
#: data, renderer or PyBullet client), and reach_colors' 12 worlds x 12 lockstep
#: envs kept 3-4 GB in every process for the whole run.
MAX_ENVS = 32


@atexit.register
def close_envs() -> None:
    """Close this process's envs while the simulators' modules are still alive."""
    for env in _ENVS.values():
        env.close()
    _ENVS.clear()


def program_of(setup: Setup) -> Any:
    key = (setup.spec, setup.universe)
    if key not in _PROGRAMS:
        import compodsl

        _PROGRAMS[key] = compodsl.compile(setup.spec, universe=setup.universe)
    return _PROGRAMS[key]


def env_of(setup: Setup, world: str, index: int = 0) -> Any:
    """The `index`-th env of a world in this process (episodes run in lockstep on several)."""
    key = (setup.spec, setup.universe, setup.backend, world, index)
    if key in _ENVS:
        _ENVS.move_to_end(key)
        return _ENVS[key]
    # never another env of this world: a job's lockstep envs are all in use together
    others = [k for k in _ENVS if k[:4] != key[:4]]
    for old in others[:max(0, len(_ENVS) + 1 - MAX_ENVS)]:
        _ENVS.pop(old).close()
    env = _ENVS[key] = program_of(setup).make_env(world, setup.backend)
    return env


def policy_of(setup: Setup, world: str, checkpoint: str, swap: tuple[str, str] | None = None) -> Any:
    """The world's policy with weights from `checkpoint` (a bank folder); `swap`
    replaces one DoV's module by another value's (the `wrong` baseline)."""
    from compodsl import checkpoint as ckpt
    from compodsl.worlds import World

    program = program_of(setup)
    bank = program.new_bank(0)
    ckpt.load(bank, checkpoint)
    w = program.world(world)
    if swap is not None:
        values = list(w.values)
        values[w.dovs.index(swap[0])] = swap[1]
        w = World(w.dovs, tuple(values))
    policy = program.policy(w, bank)
    policy.eval()
    return policy


def policy_input(t: Any) -> Any:
    """A tensor as the policy reads it: float32, uint8 images scaled to [0, 1]."""
    import torch

    return t.float().div_(255.0) if t.dtype == torch.uint8 else t.float()


def obs_tensors(obs: dict[str, np.ndarray], batch: bool = True) -> dict[str, Any]:
    """Observation arrays as the policy's float32 inputs (`policy_input`)."""
    import torch

    out = {}
    for k, v in obs.items():
        t = policy_input(torch.from_numpy(np.ascontiguousarray(v)))
        out[k] = t.unsqueeze(0) if batch else t
    return out


# ---- one collection job: some episodes of one world in one round ------------------------------
@dataclass(frozen=True)
class CollectJob:
    setup: Setup
    world: str
    round: int
    episodes: tuple[int, ...]  # episode indices within the round
    seed: int
    noise: float
    expert: tuple[str, dict[str, Any]]  # kind, parameters
    policy: str | None  # checkpoint folder of the policy to execute (DAgger), None: the expert


def collect(job: CollectJob) -> dict[str, np.ndarray]:
    """Roll out the job's episodes in lockstep (one env each, one batched policy
    call per step); return stacked observations, expert labels (`action`) and
    the episode index of each row (`episode`)."""
    import torch

    from compodsl import registry
    from compodsl.runtime.experts import act_all, build_expert

    kind, raw = job.expert
    schema = registry.get(kind)
    assert schema is not None
    p = schema.schema.model_validate(raw)
    envs = [env_of(job.setup, job.world, i) for i in range(len(job.episodes))]
    experts = [build_expert(kind, p, e.scene, e.sim) for e in envs]
    policy = policy_of(job.setup, job.world, job.policy) if job.policy else None
    half = (envs[0].action_space.high - envs[0].action_space.low) / 2.0
    rngs = [np.random.default_rng(episode_seed(job.seed, "noise", job.round, job.world, ep)) for ep in job.episodes]
    # with `conditions = N`, episode ep starts from layout ep mod N: each layout gets
    # its share of the demonstrations, as guided policy search samples per condition
    obs = [e.reset(seed=episode_seed(job.seed, "reset", job.round, job.world, ep), options={"condition": ep})[0]
           for e, ep in zip(envs, job.episodes, strict=True)]
    for ex in experts:
        ex.reset()
    rows: dict[str, list[np.ndarray]] = {name: [] for name in envs[0].observation_space.spaces}
    labels: list[np.ndarray] = []
    episode_ids: list[int] = []
    live = list(range(len(envs)))
    for _ in _steps(envs[0]):
        if not live:
            break
        expert_acts = act_all([experts[i] for i in live])
        if policy is None:
            acts = expert_acts
        else:
            with torch.no_grad():
                out = policy(stack_obs([obs[i] for i in live])).numpy().astype(np.float64)
            acts = list(out)
        still = []
        for k, i in enumerate(live):
            for name in rows:
                rows[name].append(obs[i][name])
            labels.append(expert_acts[k].astype(np.float32))
            episode_ids.append(job.episodes[i])
            act = acts[k] + job.noise * half * rngs[i].standard_normal(len(acts[k]))
            obs[i], _, terminated, truncated, _ = envs[i].step(act.astype(np.float32))
            if not (terminated or truncated):
                still.append(i)
        live = still
    out_arrays = {f"obs.{k}": np.stack(v) for k, v in rows.items()}
    out_arrays["action"] = np.stack(labels)
    out_arrays["episode"] = np.array(episode_ids, dtype=np.int64)
    return out_arrays


def stack_obs(obs: Sequence[dict[str, np.ndarray]]) -> dict[str, Any]:
    """Several envs' observations as one batch of policy inputs."""
    return obs_tensors({k: np.stack([o[k] for o in obs]) for k in obs[0]}, batch=False)


def _steps(env: Any) -> Iterator[int]:
    yield from range(env.scene.settings.horizon)


def merge(parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def jobs_for(setup: Setup, worlds: Sequence[str], round_: int, demos: int, seed: int, noise: float,
             experts: dict[str, tuple[str, dict[str, Any]]], policy: str | None, chunk: int) -> list[CollectJob]:
    """The round's jobs: each world's `demos` episodes in chunks of `chunk` (progress granularity)."""
    jobs = []
    for w in worlds:
        for start in range(0, demos, chunk):
            eps = tuple(range(start, min(demos, start + chunk)))
            jobs.append(CollectJob(setup, w, round_, eps, seed, noise, experts[w], policy))
    return jobs
