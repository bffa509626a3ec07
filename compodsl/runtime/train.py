"""Training (runtime stage 3): supervised regression of all training worlds jointly.

Takes the program's `ModuleBank`, the collected data of every training
world (observations and expert action labels) and the plan's optimiser and
budget; trains the bank in place through grouped execution
(`Program.grouped`: each module runs once per step on the samples of every
world that uses it, so shared modules get the gradient of all their
worlds), and returns the loss history.

Each step draws `batch` samples from every world (the thesis' batch of 25
per world); the loss is the mean over worlds of each world's mean over
samples of the squared action error summed over action dimensions (GPS's
Euclidean policy loss with unit precision). Adam with the spec's learning
rate, and its weight decay applied decoupled from the gradient (AdamW):
GPS adds its L2 term to a loss scaled by the local controllers' precision,
so the term's strength depends on the units of the labels. Added to our
unit-precision loss as a coupled L2 gradient, 0.005 capped the fit of
reach_positions' expert data at a train loss of 0.60 whatever the amount of
data (40 or 120 demos per world; 0.19 without it); a decoupled decay
shrinks the weights by `lr * weight_decay` per step whatever the loss's
scale. The modules' own dropout and bottlenecks are the spec's
regularisers. Whole
episodes are held out for validation; the epoch with the lowest validation
loss is kept, and a round stops after `patience` epochs without
improvement.

Resumable to the epoch: every epoch's shuffling and dropout are seeded from
(seed, round, epoch), and the weights, Adam's moments and the
early-stopping state are checkpointed after each epoch, so a run resumed
from the checkpoint computes exactly what the uninterrupted run would have.
The bank's parameters live in one buffer while training (`FlatParameters`),
so the optimiser steps one tensor with the fused kernel instead of ~40, and
the members of each batched family live in it as one padded stack, which the
family reads in one view per layer (`compodsl.lower.batched`).
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

from compodsl import checkpoint as ckpt
from compodsl.lower.flat import FlatParameters
from compodsl.runtime import files
from compodsl.runtime.collect import episode_seed, policy_input


@dataclass
class WorldData:
    """One world's samples as tensors, split by episode into train / validation rows."""

    obs: dict[str, Tensor]
    action: Tensor
    train_rows: Tensor
    val_rows: Tensor


def split_episodes(episodes: np.ndarray, fraction: float, seed: int, world: str) -> tuple[np.ndarray, np.ndarray]:
    """Rows of whole episodes: a seeded `fraction` of the episodes (at least one when
    there are two or more) for validation, the rest for training."""
    ids = np.unique(episodes)
    rng = np.random.default_rng(episode_seed(seed, "validation", world))
    n_val = min(len(ids) - 1, max(1, round(fraction * len(ids)))) if len(ids) > 1 and fraction > 0 else 0
    val_ids = set(rng.permutation(ids)[:n_val].tolist())
    is_val = np.array([e in val_ids for e in episodes])
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def world_data(arrays: dict[str, np.ndarray], fraction: float, seed: int, world: str) -> WorldData:
    """Images stay uint8 here and become [0, 1] floats batch by batch (`_inputs`): as
    float32, reach_colors' 40 demos per world and round would take 2.7 GB a round."""
    obs = {k.removeprefix("obs."): torch.from_numpy(np.ascontiguousarray(v)) if v.dtype == np.uint8
           else torch.from_numpy(v.astype(np.float32)) for k, v in arrays.items() if k.startswith("obs.")}
    tr, va = split_episodes(arrays["episode"], fraction, seed, world)
    return WorldData(obs, torch.from_numpy(arrays["action"].astype(np.float32)), torch.from_numpy(tr),
                     torch.from_numpy(va))


@dataclass
class History:
    """Per epoch: round, epoch, train loss, validation loss, seconds."""

    rows: list[dict[str, float]] = field(default_factory=list)
    best: float = math.inf
    best_epoch: int = -1
    bad: int = 0
    done: bool = False


@dataclass(frozen=True)
class TrainConfig:
    seed: int
    round: int
    epochs: int
    batch: int
    lr: float
    weight_decay: float
    betas: tuple[float, float]
    patience: int
    updates: int | None = None  # optimiser steps this round at most (caps `epochs`)
    precision: str = "fp32"  # of the training forward pass: "fp32" or "bf16" (autocast; see resolve_precision)

    def epochs_for(self, data: dict[str, WorldData]) -> int:
        """This round's epochs: `epochs`, or fewer where `updates` runs out first."""
        if self.updates is None:
            return self.epochs
        return max(1, min(self.epochs, self.updates // steps_per_epoch(data, self.batch)))


def native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (AMX tiles or AVX-512
    BF16). Elsewhere torch emulates it: reach_colors' bf16 step took 4.9 s on
    an AVX2-only EPYC against 0.63 s in float32, and 0.24 s against 0.47 s on
    a Xeon with AMX."""
    cpu = torch.cpu
    return bool(cpu._is_amx_tile_supported() or cpu._is_avx512_bf16_supported())


def resolve_precision(setting: str) -> str:
    """The training forward's precision on this machine: `auto` is bf16 where
    the CPU has native bf16, fp32 elsewhere; `fp32` and `bf16` are taken as
    given (an emulated `bf16` with a warning)."""
    if setting == "auto":
        return "bf16" if native_bf16() else "fp32"
    if setting == "bf16" and not native_bf16():
        warnings.warn("precision = \"bf16\" on a CPU without native bf16 (no AMX, no AVX-512 BF16): torch "
                      "emulates it, several times slower than fp32; `precision = \"auto\"` picks fp32 here",
                      RuntimeWarning, stacklevel=2)
    return setting


def steps_per_epoch(data: dict[str, WorldData], batch: int) -> int:
    """One epoch passes once over the largest world's training rows."""
    return max(1, math.ceil(max(len(d.train_rows) for d in data.values()) / batch))


def _inputs(v: Tensor, rows: Tensor) -> Tensor:
    return policy_input(v[rows])  # type: ignore[no-any-return]


def _squared_errors(policy: Any, data: dict[str, WorldData], rows: dict[str, Tensor],
                    precision: str = "fp32") -> dict[str, Tensor]:
    """Each world's per-sample squared action error, summed over action dimensions."""
    batch = {w: {k: _inputs(v, rows[w]) for k, v in d.obs.items()} for w, d in data.items()}
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        pred = policy(batch)
    return {w: ((pred[w].float() - data[w].action[rows[w]]) ** 2).sum(dim=-1) for w in data}


class EpochRows:
    """One world's training rows for one epoch, in the order its steps read them.

    Float fields and the actions are gathered once per epoch, so that a step reads
    a slice (a view) instead of indexing every field of every world; uint8 images
    are indexed and converted step by step (as float32 a round's images would not fit)."""

    def __init__(self, d: WorldData, order: Tensor) -> None:
        self.order = order
        self.obs = {k: v if v.dtype == torch.uint8 else v[order] for k, v in d.obs.items()}
        self.action = d.action[order]

    def batch(self, start: int, n: int) -> tuple[dict[str, Tensor], Tensor]:
        rows = slice(start, start + n)
        obs = {k: policy_input(v[self.order[rows]]) if v.dtype == torch.uint8 else v[rows]
               for k, v in self.obs.items()}
        return obs, self.action[rows]


def _batch_loss(policy: Any, epochs: dict[str, EpochRows], start: int, n: int, precision: str = "fp32") -> Tensor:
    """Mean over worlds of each world's mean squared action error (summed over action dims), on
    rows start..start+n of every world. Every world has n rows, so that is the sum of all squared
    errors over n x worlds, computed on the root family's outputs as they come (no split by world)."""
    obs, target = {}, {}
    for w, e in epochs.items():
        obs[w], target[w] = e.batch(start, n)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        total = policy.squared_error(obs, target)
    return total / (n * len(epochs))


def _validation_loss(policy: Any, data: dict[str, WorldData], chunk: int = 256) -> float:
    """The training loss over every validation row, in float32, `chunk` rows per world at a
    time (all of reach_colors' validation images at once would take gigabytes)."""
    sums = {w: 0.0 for w in data}
    longest = max(len(d.val_rows) for d in data.values())
    for start in range(0, longest, chunk):
        part = {w: d for w, d in data.items() if start < len(d.val_rows)}
        errors = _squared_errors(policy, part, {w: d.val_rows[start:start + chunk] for w, d in part.items()})
        for w, e in errors.items():
            sums[w] += float(e.sum())
    return float(np.mean([sums[w] / len(d.val_rows) for w, d in data.items()]))


def train_round(program: Any, bank: Any, data: dict[str, WorldData], cfg: TrainConfig, state_dir: Path,
                on_epoch: Callable[[dict[str, float]], None] | None = None,
                stop_after_epoch: int | None = None) -> History:
    """Train one round (resuming from `state_dir` when it holds this round's
    last epoch); leaves the best epoch's weights in `bank`."""
    worlds = list(data)
    policy = program.grouped(worlds, bank)
    # batched families read their members' weights as padded stacks homed in the buffer
    blocks = [b for b in policy.parameter_blocks() if all(p.requires_grad for p in b.params)]
    flat = FlatParameters((p for p in bank.parameters() if p.requires_grad), blocks=blocks)
    params: list[Tensor] = [flat.flat]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, betas=cfg.betas, fused=True)
    history = History()
    start = 0
    if (state_dir / "last" / "state.json").exists():
        start, history = _restore(bank, opt, params, state_dir)
    steps = steps_per_epoch(data, cfg.batch)
    has_val = all(len(d.val_rows) > 0 for d in data.values())
    for epoch in range(start, cfg.epochs_for(data)):
        if history.done:
            break
        t0 = time.perf_counter()
        gen = torch.Generator().manual_seed(episode_seed(cfg.seed, "epoch", cfg.round, epoch))
        torch.manual_seed(episode_seed(cfg.seed, "dropout", cfg.round, epoch))
        epochs = {w: EpochRows(d, _cycle(d.train_rows[torch.randperm(len(d.train_rows), generator=gen)], 0,
                                         steps * cfg.batch)) for w, d in data.items()}
        policy.train()
        total = 0.0
        for s in range(steps):
            loss = _batch_loss(policy, epochs, s * cfg.batch, cfg.batch, cfg.precision)
            flat.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach())
        policy.eval()
        with torch.no_grad():
            val = _validation_loss(policy, data) if has_val else total / steps
        row = {"round": cfg.round, "epoch": epoch, "train_loss": total / steps, "val_loss": val,
               "seconds": time.perf_counter() - t0}
        history.rows.append(row)
        if val < history.best - 1e-12:
            history.best, history.best_epoch, history.bad = val, epoch, 0
            _save_bank(bank, program, state_dir / "best")
        else:
            history.bad += 1
            history.done = history.bad >= cfg.patience
        _checkpoint(bank, program, opt, params, history, epoch + 1, state_dir)
        if on_epoch:
            on_epoch(row)
        if stop_after_epoch is not None and epoch + 1 >= stop_after_epoch:
            raise Interrupted(f"stopped after epoch {epoch + 1} of round {cfg.round}")
    if (state_dir / "best").exists():
        ckpt.load(bank, state_dir / "best")
    return history


class Interrupted(Exception):
    """Raised where a test asks the run to stop, as a crash would."""


def _cycle(order: Tensor, start: int, n: int) -> Tensor:
    idx = torch.arange(start, start + n) % len(order)
    return order[idx]


def _save_bank(bank: Any, program: Any, path: Path) -> None:
    files.write_folder(path, lambda tmp: ckpt.save(bank, program, tmp))


def _checkpoint(bank: Any, program: Any, opt: torch.optim.Optimizer, params: list[Tensor], history: History,
                next_epoch: int, state_dir: Path) -> None:
    def fill(tmp: Path) -> None:
        ckpt.save(bank, program, tmp)
        state = opt.state_dict()
        tensors: dict[str, Tensor] = {}
        for i, s in state["state"].items():
            for k, v in s.items():
                tensors[f"{i}.{k}"] = torch.as_tensor(v).detach().clone().contiguous()
        save_file(tensors, str(tmp / "optimizer.safetensors"))
        meta = {"next_epoch": next_epoch, "param_groups": state["param_groups"], "history": history.rows,
                "best": history.best if math.isfinite(history.best) else None, "best_epoch": history.best_epoch,
                "bad": history.bad, "done": history.done}
        (tmp / "state.json").write_text(json.dumps(meta))

    files.write_folder(state_dir / "last", fill)


def _restore(bank: Any, opt: torch.optim.Optimizer, params: list[Tensor], state_dir: Path) -> tuple[int, History]:
    last = state_dir / "last"
    ckpt.load(bank, last)
    meta = json.loads((last / "state.json").read_text())
    tensors = load_file(str(last / "optimizer.safetensors"))
    state: dict[int, dict[str, Tensor]] = {}
    for key, v in tensors.items():
        i, _, name = key.partition(".")
        state.setdefault(int(i), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    h = History(meta["history"], meta["best"] if meta["best"] is not None else math.inf, meta["best_epoch"],
                meta["bad"], meta["done"])
    return int(meta["next_epoch"]), h
