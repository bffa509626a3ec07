"""Training with glibc's default heap against the run's setting (`compodsl.runtime.memory`).

`compodsl run` calls `keep_freed_memory()` before it trains: glibc then keeps blocks
up to 32 MiB in its heap and no longer trims it, so a step reuses the pages the step
before it freed instead of faulting fresh zeroed ones in. Both configurations
run the runtime's own training loop (`compodsl.runtime.train.train_round`: batches
drawn from uint8 images as collection stores them, the grouped policy, fused AdamW
over the flat buffer, validation and a checkpoint each epoch) on the same synthetic
data and initial weights, each in a fresh process (the setting is process-wide and
cannot be undone), taking turns so that both see the same machine load:

- baseline: glibc's defaults (dynamic mmap threshold, trimming on);
- candidate: `keep_freed_memory()`, as `compodsl run` trains.

For `reach_colors` (images, bf16 where the CPU has it, as its spec trains) and
`reach_positions` (state), at the specs' batch of 25 samples per world. Prints one
line per process and one JSON line: per bank the median over rounds of the
baseline's seconds per step over the candidate's in the same round (> 1: the
setting is faster), with page faults and system time per step.

    python bench/allocator.py [--rounds N] [--steps S]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

from turns import child_env, in_turns, paired

ROOT = Path(__file__).resolve().parents[1]
BANKS = {"image": "specs/modular/reach_colors.compo", "state": "specs/modular/reach_positions.compo"}


def measure(bank: str, keep: bool, steps: int) -> dict[str, float]:
    """One configuration in this process: seconds, page faults and system seconds per
    training step over `steps` steps (after one untimed epoch)."""
    import numpy as np
    import torch

    import compodsl
    from compodsl.runtime.memory import keep_freed_memory
    from compodsl.runtime.plan import make_plan
    from compodsl.runtime.train import TrainConfig, resolve_precision, train_round, world_data

    applied = keep_freed_memory() if keep else False
    torch.set_num_threads(1)  # as `compodsl run` trains by default
    os.chdir(ROOT)
    p = compodsl.compile(BANKS[bank])
    plan = make_plan(p, "full")
    batch, epoch_steps = plan.train.batch, 20
    rng = np.random.default_rng(0)
    data = {}
    for w in p.train_worlds():
        pol = p.policy(w)
        episodes, length = 6, (epoch_steps * batch) // 5  # 5 episodes train, 1 validates
        n = episodes * length
        arrays = {f"obs.{k}": rng.integers(0, 256, (n, *s), dtype=np.uint8) if len(s) == 3
                  else rng.standard_normal((n, *s)).astype(np.float32) for k, s in pol.obs_shapes().items()}
        arrays["action"] = rng.standard_normal((n, p.compilation.need_shapes().action_size(w))).astype(np.float32)
        arrays["episode"] = np.repeat(np.arange(episodes), length)
        data[w.name] = world_data(arrays, 1 / 6, 0, w.name)
    bank_ = p.new_bank(seed=0).train()
    epochs = 1 + max(1, steps // epoch_steps)
    cfg = TrainConfig(seed=0, round=0, epochs=epochs, batch=batch, lr=1e-3, weight_decay=0.005, betas=(0.9, 0.999),
                      patience=epochs + 1, precision=resolve_precision(plan.train.precision))
    marks: list[tuple[float, float, int]] = []

    def mark(_: dict[str, float]) -> None:
        r = resource.getrusage(resource.RUSAGE_SELF)
        marks.append((time.perf_counter(), r.ru_stime, r.ru_minflt))

    with tempfile.TemporaryDirectory() as tmp:
        train_round(p, bank_, data, cfg, Path(tmp), on_epoch=mark)
    (t0, s0, f0), (t1, s1, f1) = marks[0], marks[-1]  # from the end of the untimed epoch
    timed = (len(marks) - 1) * epoch_steps
    return {"step_ms": (t1 - t0) / timed * 1e3, "sys_ms": (s1 - s0) / timed * 1e3, "faults": (f1 - f0) / timed,
            "applied": applied, "precision": cfg.precision}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=4, help="turns per configuration and bank")
    ap.add_argument("--steps", type=int, default=100, help="timed training steps per process")
    ap.add_argument("--banks", nargs="+", choices=sorted(BANKS), default=list(BANKS))
    ap.add_argument("--child", nargs=2, metavar=("BANK", "KEEP"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.child[0], args.child[1] == "1", args.steps)))
        return
    env = child_env(ROOT)
    results = []
    for bank in args.banks:
        base, cand = in_turns(
            [sys.executable, __file__, "--steps", str(args.steps), "--child", bank], args.rounds, env, bank,
            lambda row: f"{row['step_ms']:.1f} ms/step, {row['faults']:.0f} faults, {row['sys_ms']:.1f} ms system")
        runs = {"baseline": base, "candidate": cand}
        results.append({
            "bank": bank, "spec": BANKS[bank], "precision": cand[0]["precision"], "applied": cand[0]["applied"],
            "ratio_paired": paired(base, cand, "step_ms"),
            **{f"{name}_step_ms": round(statistics.median(r["step_ms"] for r in rs), 2) for name, rs in runs.items()},
            **{f"{name}_faults": round(statistics.median(r["faults"] for r in rs)) for name, rs in runs.items()},
            **{f"{name}_sys_ms": round(statistics.median(r["sys_ms"] for r in rs), 2) for name, rs in runs.items()},
        })
    print(json.dumps({
        "bench": "allocator", "ratio": results[0]["ratio_paired"],
        "baseline": "glibc's default heap (dynamic mmap threshold, trimming)",
        "candidate": "keep_freed_memory(): mmap threshold 32 MiB, no trimming, as compodsl run trains",
        "timing": f"runtime train_round, {args.steps} steps a process after an untimed epoch, {args.rounds} "
                  "processes per configuration taking turns; ratio_paired = median of baseline / candidate "
                  "seconds per step within a turn",
        "load_avg": round(os.getloadavg()[0], 2), "cores": os.cpu_count(), "results": results,
    }))


if __name__ == "__main__":
    main()
