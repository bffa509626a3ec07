"""Grouped multi-world training steps against the per-world loop (issue 3).

For the `reach_positions` (state) and `reach_colors` (image) module banks, at
25 and 256 samples per training world, one full training step (forward,
backward, Adam) is timed in one run, on the same data and the same initial
weights:

- baseline: the per-world loop, each training world's `WorldPolicy` on its
  own samples, the runtime's loss (squared error, mean over samples and worlds);
- candidates: grouped execution (`GroupedPolicy`) with its default
  `strategy="auto"` (families of linear layers run all their members as one
  padded batched call per layer, `compodsl.lower.batched`, where that should
  pay, on weights homed as padded stacks in the optimiser's buffer; the other
  families gather), and with `strategy="gather"` (each bank module runs once
  on all samples routed to it, gather/scatter by world).

Each bank's steps run in the precision its spec trains with, resolved as `compodsl
run` resolves it (reach_colors' `precision = "auto"` is bf16 under autocast on a CPU
with native bf16; `--precision fp32` measures as the benches before session 28 did).
The process keeps freed blocks in its heap as `compodsl run` does
(`compodsl.runtime.memory.keep_freed_memory`; `--heap default` for glibc's own
setting, as the benches before session 29 ran). The methods take turns so that all see the same machine load; on the state
bank a turn is a few steps back to back after an untimed one, as training
runs them (single interleaved steps are reported too, as `*_cold`). Every
method steps fused Adam over one flat buffer (`FlatParameters`), as the
runtime trains. Prints one JSON line; `ratio` = loop time / default (`auto`)
grouped time for the state bank at 25 samples per world (goal >= 2.5),
`results` has every configuration (goal >= 1.0 for the image bank).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

import compodsl
from compodsl.lower.flat import FlatParameters
from compodsl.lower.grouped import GroupedPolicy
from compodsl.passes.infer_shapes import ShapeInference
from compodsl.program import Program
from compodsl.runtime.memory import keep_freed_memory
from compodsl.runtime.plan import make_plan
from compodsl.runtime.train import resolve_precision

ROOT = Path(__file__).resolve().parents[1]
BANKS = {"state": "specs/modular/reach_positions.compo", "image": "specs/modular/reach_colors.compo"}


def batch_for(p: Program, n: int, seed: int) -> tuple[dict[str, dict[str, torch.Tensor]], dict[str, torch.Tensor]]:
    gen = torch.Generator().manual_seed(seed)
    obs, targets = {}, {}
    for w in p.train_worlds():
        pol = p.policy(w)
        obs[w.name] = {k: torch.rand((n,) + s, generator=gen) for k, s in pol.obs_shapes().items()}
        for a in p.spec.of_kind(compodsl.ir.Attention):
            obs[w.name][a.name] = torch.rand((n,) + ShapeInference(p.compilation).proposals_shape(a), generator=gen)
        targets[w.name] = torch.randn(n, p.compilation.need_shapes().action_size(w), generator=gen)
    return obs, targets


def make_steps(p: Program, n: int, precision: str = "fp32") -> tuple[dict[str, Callable[[], float]], list[str]]:
    """One training step per method, each on the parameter layout it trains with:
    the loop and `gather` on one bank in one flat buffer, `auto` on a second bank
    with the same initial weights whose batched families' members live as
    padded stacks in its buffer (`GroupedPolicy.parameter_blocks`), as the
    runtime trains. Every method steps fused Adam over its one buffer, and runs
    its forward pass and loss in `precision` (bf16: under autocast, as the
    runtime's `precision = "auto"` trains where the CPU has native bf16)."""
    worlds = p.train_worlds()
    obs, targets = batch_for(p, n, seed=1)
    torch.manual_seed(0)
    bank = p.new_bank(seed=0).train()
    flat = FlatParameters(bank.parameters())
    opt = flat.adam(lr=1e-3, weight_decay=0.005)
    policies = [p.policy(w, bank=bank) for w in worlds]
    gather = GroupedPolicy(p, worlds, bank, strategy="gather")
    bank_b = p.new_bank(seed=0).train()
    auto = GroupedPolicy(p, worlds, bank_b, strategy="auto")
    flat_b = FlatParameters(bank_b.parameters(), blocks=auto.parameter_blocks())
    opt_b = flat_b.adam(lr=1e-3, weight_decay=0.005)

    def loop_loss() -> torch.Tensor:
        # the runtime's loss (compodsl.runtime.train): squared action error summed over action
        # dimensions, mean over samples and worlds
        return torch.stack([torch.nn.functional.mse_loss(pol(obs[pol.world.name]), targets[pol.world.name],
                                                         reduction="sum")
                            for pol in policies]).sum() / (n * len(worlds))

    def grouped_loss(policy: GroupedPolicy) -> torch.Tensor:
        # the same loss, as the runtime computes it (GroupedPolicy.squared_error: on the root
        # family's outputs as they come, no scatter back to worlds)
        return policy.squared_error(obs, targets) / (n * len(worlds))

    def step(loss_fn: Callable[[], torch.Tensor], f: FlatParameters, o: torch.optim.Optimizer) -> Callable[[], float]:
        def run() -> float:
            f.zero_grad()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
                loss = loss_fn()
            loss.backward()
            o.step()
            return float(loss.detach())
        return run

    with torch.no_grad():  # every method computes the same loss on the same data and weights
        bank.eval()
        bank_b.eval()
        a, b, c = float(loop_loss()), float(grouped_loss(gather)), float(grouped_loss(auto))
        bank.train()
        bank_b.train()
    assert abs(a - b) <= 1e-5 * max(1.0, abs(a)) and abs(a - c) <= 1e-5 * max(1.0, abs(a)), (a, b, c)

    batched = sorted(f for f, bf in auto.batched.items() if bf is not None)
    return {"loop": step(loop_loss, flat, opt), "gather": step(lambda: grouped_loss(gather), flat, opt),
            "auto": step(lambda: grouped_loss(auto), flat_b, opt_b)}, batched


def timed(steps: dict[str, Callable[[], float]], rounds: int, chunk: int = 1, warm: bool = False,
          warmup: int = 2) -> dict[str, list[float]]:
    """Seconds per step of each method, one sample per round, over rounds in which the
    methods take turns running `chunk` steps back to back (after one untimed step
    where `warm`), each chunk's mean being one sample. Turns share the machine's
    load between methods; the minimum is the sample least disturbed by other
    jobs on these cores. Training runs a method's steps back to back; a single
    step right after another method's finds the caches holding that method's
    data, which costs a small step relatively more (`chunk=1`, `warm=False`:
    every step cold, reported as `*_cold`)."""
    for _ in range(warmup):
        for f in steps.values():
            f()
    times: dict[str, list[float]] = {k: [] for k in steps}
    names = list(steps)
    for i in range(rounds):
        for k in names[i % len(names):] + names[:i % len(names)]:  # each method leads in turn
            f = steps[k]
            if warm:
                f()
            t = time.perf_counter()
            for _ in range(chunk):
                f()
            times[k].append((time.perf_counter() - t) / chunk)
    return times


def paired(times: dict[str, list[float]], a: str, b: str) -> float:
    """Median over rounds of a's time over b's in the same round: the two ran
    seconds apart, so a drift of the host's speed cancels out of each ratio."""
    return statistics.median(x / y for x, y in zip(times[a], times[b], strict=True))


def paired_interval(times: dict[str, list[float]], a: str, b: str, draws: int = 2000) -> tuple[float, float]:
    """A 95% bootstrap interval of `paired`: the median of the within-round ratios
    over rounds drawn again with replacement (seeded, so a run's interval repeats):
    how far this run's paired ratio could be from the host's, given its rounds' spread."""
    ratios = [x / y for x, y in zip(times[a], times[b], strict=True)]
    rng = random.Random(0)
    medians = sorted(statistics.median(rng.choices(ratios, k=len(ratios))) for _ in range(draws))
    return medians[int(0.025 * draws)], medians[int(0.975 * draws) - 1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=30, help="timed turns per method (state bank)")
    ap.add_argument("--chunk", type=int, default=5, help="steps back to back per turn (state bank)")
    ap.add_argument("--image-rounds", type=int, default=30,
                    help="timed steps per method (image bank): its steps swing by a third on these cores, and with "
                         "10 rounds the fastest-step ratio ranged 0.89-1.00 (25 samples per world) and 0.68-1.19 "
                         "(256) between runs")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: the cores are shared, more threads only add contention)")
    ap.add_argument("--banks", nargs="+", choices=sorted(BANKS), default=list(BANKS))
    ap.add_argument("--precision", choices=["spec", "fp32", "bf16"], default="spec",
                    help="the training forward's precision (default: the spec's train block, resolved as "
                         "`compodsl run` resolves it: reach_colors' `auto` is bf16 on a CPU with native bf16)")
    ap.add_argument("--heap", choices=["run", "default"], default="run",
                    help="run: freed blocks stay in the heap, as `compodsl run` trains; default: glibc's own setting")
    args = ap.parse_args()
    heap = "kept" if args.heap == "run" and keep_freed_memory() else "default"
    if args.threads:
        torch.set_num_threads(args.threads)
    os.chdir(ROOT)
    results = []
    for bank, spec in BANKS.items():
        if bank not in args.banks:
            continue
        p = compodsl.compile(spec)
        precision = resolve_precision(make_plan(p, "full").train.precision if args.precision == "spec"
                                      else args.precision)
        for n in (25, 256):
            rounds = args.rounds if bank == "state" else args.image_rounds
            steps, batched = make_steps(p, n, precision)
            # image steps are compute-bound (100 ms and more): one cold step per turn is
            # representative there, and chunks would take minutes
            samples = timed(steps, rounds, chunk=args.chunk, warm=True) if bank == "state" else timed(steps, rounds)
            t = {k: (min(v), statistics.median(v)) for k, v in samples.items()}
            row = {"bank": bank, "samples_per_world": n, "worlds": len(p.train_worlds()),
                   "modules": p.module_count(), "precision": precision,
                   **{f"{k}_ms": round(v[0] * 1e3, 3) for k, v in t.items()},
                   **{f"{k}_median_ms": round(v[1] * 1e3, 3) for k, v in t.items()},
                   "ratio_auto": round(t["loop"][0] / t["auto"][0], 3),
                   "ratio_gather": round(t["loop"][0] / t["gather"][0], 3),
                   "ratio_auto_median": round(t["loop"][1] / t["auto"][1], 3),
                   "ratio_auto_paired": round(paired(samples, "loop", "auto"), 3),
                   "ratio_auto_paired_ci95": [round(v, 3) for v in paired_interval(samples, "loop", "auto")],
                   "ratio_gather_paired": round(paired(samples, "loop", "gather"), 3),
                   "batched_families": batched}
            if bank == "state":
                cold = timed(steps, rounds * args.chunk)
                row |= {f"{k}_cold_ms": round(min(v) * 1e3, 3) for k, v in cold.items()}
                row["ratio_auto_cold"] = round(min(cold["loop"]) / min(cold["auto"]), 3)
            results.append(row)
            print(json.dumps(results[-1]), flush=True)
    head = next((r for r in results if r["bank"] == "state" and r["samples_per_world"] == 25), results[0])
    image_min = min((r["ratio_auto"] for r in results if r["bank"] == "image"), default=None)
    image_paired_min = min((r["ratio_auto_paired"] for r in results if r["bank"] == "image"), default=None)
    load = os.getloadavg()[0]
    print(json.dumps({
        "bench": "multiworld", "ratio": head["ratio_auto"],
        "baseline": "per-world loop of WorldPolicy (forward, backward, Adam), reach_positions, 25 samples/world",
        "candidate": "GroupedPolicy, default strategy auto, members of batched families homed as padded stacks "
                     "(gather: gather/scatter only, in results)",
        "goal": {"state": 2.5, "image": 1.0},
        "image_ratio_min": image_min, "image_ratio_paired_min": image_paired_min,
        "threads": torch.get_num_threads(), "heap": heap, "load_avg": round(load, 2), "cores": os.cpu_count(),
        "timing": f"state bank: fastest of turns of {args.chunk} steps back to back after a warm step "
                  "(*_cold: single interleaved steps); image bank: fastest of single interleaved steps; "
                  "medians, and *_paired (median over rounds of the two methods' ratio within a round, with a 95% "
                  "bootstrap interval over rounds for auto), in results",
        "results": results,
    }))


if __name__ == "__main__":
    main()
