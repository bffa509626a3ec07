"""Shared by the Chapter 6 diagnosis probes (docs/results/chapter6.md, "Why CPV underfits").

Loads the full budget's dataset exactly as `compodsl run specs/cpv/crafting.compo --budget full`
does (40k pairs, seed 0; `COMPODSL_DATASETS` names the cache, built on a miss in about 4-7 min),
labels every demonstration step with the skill the task is at, and draws the observations the
probes compare: the spec's 33x30x3 image (0-255 or 0-1), the one-hot cell grid of the authors'
`render_mode = "one_hot"` (11x10x9), and that grid re-centred on the agent (egocentric, 20x19x10).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from compodsl_grid import compile_world, render
from compodsl_grid.state import GridState
from numpy.typing import NDArray
from torch import nn

from compodsl import cpv
from compodsl.datasets import load_or_build
from compodsl.program import compile
from compodsl.sequences import TaskProgram, progress

ROOT = Path(__file__).resolve().parents[4]
PROGRAM = compile(ROOT / "specs" / "cpv" / "crafting.compo")
M = compile_world(PROGRAM.spec)
TP = TaskProgram.from_spec(PROGRAM.spec)
assert TP.expert is not None
DATA = load_or_build(PROGRAM.spec, M, TP.expert.family, 40_000, 0,
                     Path(os.environ.get("COMPODSL_DATASETS", "/tmp/compodsl-datasets")),
                     TP.expert.noise, TP.expert.steps_per_skill)
SKILLS = {s.name: s for s in TP.expert.family.pool}
NAMES = DATA.manifest["skills"]


def steps_with_skill(pairs: Iterable[int]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """(state index, number of the skill the task is at, expert action) for every step of the pairs' demos."""
    idx, sk, act = [], [], []
    for i in pairs:
        a, b = int(DATA.offsets[i]), int(DATA.offsets[i + 1])
        task = tuple(SKILLS[n] for n in DATA.task(i))
        done, start = 0, DATA.states.counts[a].copy()
        for t in range(a, b - 1):
            idx.append(t)
            sk.append(NAMES.index(task[done].name))
            act.append(int(DATA.actions[t]))
            done, start = progress(task, M.kinds, done, start, DATA.states.counts[t + 1])
            if done == len(task):
                break
    return np.array(idx), np.array(sk), np.array(act)


def onehot(states: GridState) -> NDArray[np.float32]:
    """[B, R+1, C, K+1]: a channel per kind and one for the agent; status row: the held kind, hunger."""
    n, R, C = states.cells.shape
    K = M.n_kinds
    x = np.zeros((n, R + 1, C, K + 1), np.float32)
    b, r, c = np.arange(n)[:, None, None], np.arange(R)[None, :, None], np.arange(C)[None, None, :]
    cells = states.cells.astype(np.int64)
    x[b, r, c, cells - 1] = cells > 0
    x[np.arange(n), states.agent[:, 0], states.agent[:, 1], K] = 1
    held = states.held.astype(np.int64)
    x[np.arange(n), R, 1, held - 1] = held > 0
    x[:, R, 0, K] = states.hunger
    return x


def egocentric(states: GridState) -> NDArray[np.float32]:
    """The one-hot grid in a (2R-1)x(2C-1) window centred on the agent (an extra channel marks
    cells outside the grid), the status row below."""
    x = onehot(states)
    n, R1, C, ch = x.shape
    R = R1 - 1
    canvas = np.zeros((n, 3 * R - 2, 3 * C - 2, ch + 1), np.float32)
    canvas[..., ch] = 1
    canvas[:, R - 1: 2 * R - 1, C - 1: 2 * C - 1, :ch] = x[:, :R]
    canvas[:, R - 1: 2 * R - 1, C - 1: 2 * C - 1, ch] = 0
    rows = states.agent[:, 0].astype(np.int64)[:, None] + np.arange(2 * R - 1)  # window rows in the canvas
    cols = states.agent[:, 1].astype(np.int64)[:, None] + np.arange(2 * C - 1)
    out = np.zeros((n, 2 * R, 2 * C - 1, ch + 1), np.float32)
    out[:, : 2 * R - 1] = canvas[np.arange(n)[:, None, None], rows[:, :, None], cols[:, None, :]]
    out[:, 2 * R - 1, :C, :ch] = x[:, R]
    return out


CHANNELS = {"rgb255": 3, "rgb1": 3, "onehot": 9, "ego": 10}


def observe(states: GridState, kind: str) -> torch.Tensor:
    """Channels-first float observations of one kind."""
    if kind == "onehot":
        x = torch.from_numpy(onehot(states))
    elif kind == "ego":
        x = torch.from_numpy(egocentric(states))
    else:
        x = torch.from_numpy(render(M, states)).float()
        x = x if kind == "rgb255" else x / 255.0
    return x.permute(0, 3, 1, 2)


def tower(kind: str, in_ch: int) -> nn.Sequential:
    """specs/lib/crafting_nets.compo's conv tower (16/32/64, dense 512); on cell grids the first
    convolution has stride 1 (one cell per position already)."""
    first = nn.Conv2d(in_ch, 16, 3, stride=3) if kind.startswith("rgb") else nn.Conv2d(in_ch, 16, 3, 1, 1)
    return nn.Sequential(first, nn.ReLU(), nn.Conv2d(16, 32, 5, 2, 2), nn.ReLU(), nn.Conv2d(32, 64, 3, 2, 1),
                         nn.ReLU(), nn.Flatten(), nn.LazyLinear(512))


def full_trainer(seed: int, steps: int, precision: str = "fp32") -> tuple[Any, cpv.PlanPolicy, cpv.Trainer, float]:
    """CPV-Full's module bank (seed `seed`), its policy, its trainer as `--budget full` sets it up (trainer seed
    `seed`, up to `steps` batches, the forward in `precision`) and the frames' pixel peak: what run seed 0's
    model `seed` trains with. The probes before session 25 trained in float32."""
    spec = PROGRAM.spec
    settings, peak = cpv.train_settings(spec, "full"), cpv.image_peak(spec)
    bank = PROGRAM.new_bank(seed)
    policy = cpv.PlanPolicy(PROGRAM, bank=bank)
    return bank, policy, cpv.Trainer(policy, M, DATA, settings, seed, steps, peak, precision), peak


def success(policy: cpv.PlanPolicy, peak: float, seed: int, names: list[str] | None = None) -> dict[str, float]:
    """Success % on the run's own 100 episodes of each Table 6.1 case (those in `names`, or all)."""
    out = {}
    policy.eval()
    for i, c in enumerate(TP.settings):
        if names is not None and c.name not in names:
            continue
        eps = cpv.episodes(M, c, 100, seed=10_000 + seed + 100 * i)
        ok = cpv.rollout(M, eps, cpv.policy_actor(policy, getattr(c, "combine", "sum"), seed=seed), c.horizon, peak)
        out[c.name] = round(100 * float(ok.mean()), 1)
    policy.train()
    return out
