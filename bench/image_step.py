"""What each choice buys in the image bank's training step (issue 5, reach_colors).

One grouped training step (forward, backward, fused AdamW over the flat
buffer, as `compodsl run` trains) of `reach_colors`' bank: 11 training worlds
x 25 images of 80x64 plus the arm state, the thesis' task module (two 3x3
convolutions, spatial softmax, dense, 12-unit bottleneck). Configurations,
timed in one run on the same data, steps interleaved so that they share the
machine's load:

- `fp32/elementwise`: the spatial softmax as an elementwise product and sum
  over H*W (the implementation before this bench), float32: the baseline;
- `fp32`: the spatial softmax as one matmul (`compodsl.lower.layers`);
- `fp32/channels_last`: the same with convolutions in channels_last;
- `bf16`: the training forward under bfloat16 autocast (`precision = "bf16"`),
  what `specs/modular/reach_colors.compo` trains with;
- each of `fp32` and `bf16` at `--threads` threads as well (default 2), for an
  otherwise idle machine.

Prints one line per configuration and one JSON line: ratio = baseline time /
`bf16` time at one thread (> 1: faster).

    python bench/image_step.py [--rounds N] [--threads T]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from multiworld import batch_for

import compodsl
from compodsl.lower import layers
from compodsl.lower.flat import FlatParameters

ROOT = Path(__file__).resolve().parents[1]
SPEC = "specs/modular/reach_colors.compo"


def elementwise_spatial_softmax(self: layers.SpatialSoftmax, x: torch.Tensor, env: dict[str, torch.Tensor]) -> torch.Tensor:
    """The earlier formula: expected x and y by elementwise product and sum."""
    p = torch.softmax(x.flatten(2), dim=-1)
    return torch.cat([(p * self.grid[:, 0]).sum(-1), (p * self.grid[:, 1]).sum(-1)], dim=-1)


def make_step(precision: str, channels_last: bool) -> Callable[[], float]:
    program = compodsl.compile(ROOT / SPEC)
    torch.manual_seed(0)
    bank = program.new_bank(seed=0).train()
    flat = FlatParameters(bank.parameters())
    opt = torch.optim.AdamW([flat.flat], lr=1e-3, weight_decay=0.005, fused=True)
    obs, targets = batch_for(program, 25, seed=1)
    if channels_last:
        bank.to(memory_format=torch.channels_last)
    policy = program.grouped([w.name for w in program.train_worlds()], bank)

    def step() -> float:
        flat.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            out = policy(obs)
        loss = torch.stack([((out[w].float() - targets[w]) ** 2).sum(-1).mean() for w in out]).mean()
        loss.backward()
        opt.step()
        return float(loss.detach())

    return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=5, help="timed steps per configuration")
    ap.add_argument("--threads", type=int, default=2, help="threads of the multi-threaded configurations")
    args = ap.parse_args()
    os.chdir(ROOT)
    matmul = layers.SpatialSoftmax.forward
    configs: dict[str, tuple[Callable[[], float], int, bool]] = {}  # name -> (step, threads, elementwise)
    configs["fp32/elementwise"] = (make_step("fp32", False), 1, True)
    configs["fp32"] = (make_step("fp32", False), 1, False)
    configs["fp32/channels_last"] = (make_step("fp32", True), 1, False)
    configs["bf16"] = (make_step("bf16", False), 1, False)
    configs[f"fp32/{args.threads}threads"] = (make_step("fp32", False), args.threads, False)
    configs[f"bf16/{args.threads}threads"] = (make_step("bf16", False), args.threads, False)
    times: dict[str, list[float]] = {k: [] for k in configs}
    for r in range(args.rounds + 1):  # round 0 warms up
        for name, (step, threads, elementwise) in configs.items():
            torch.set_num_threads(threads)
            layers.SpatialSoftmax.forward = elementwise_spatial_softmax if elementwise else matmul  # type: ignore[method-assign]
            t = time.perf_counter()
            step()
            if r:
                times[name].append(time.perf_counter() - t)
    layers.SpatialSoftmax.forward = matmul  # type: ignore[method-assign]
    best = {k: min(v) for k, v in times.items()}
    for k, v in times.items():
        print(f"{k:22s} min {best[k] * 1e3:7.1f} ms  median {statistics.median(v) * 1e3:7.1f} ms  "
              f"x{best['fp32/elementwise'] / best[k]:.2f}")
    print(json.dumps({"bench": "image_step", "ratio": round(best["fp32/elementwise"] / best["bf16"], 3),
                      "baseline": "fp32/elementwise, 1 thread", "candidate": "bf16, 1 thread",
                      "seconds": {k: round(v, 4) for k, v in best.items()}, "rounds": args.rounds,
                      "load": os.getloadavg()[0]}))


if __name__ == "__main__":
    main()
