"""bfloat16 autocast against float32 for CPV-Full's training (docs/results/chapter6.md, session 25).

`time`: seconds per training batch of 256 in each precision, on one batch and the same weights, the two
precisions taking turns (12 rounds, one thread), and their paired ratio.
`learn PRECISION STOP`: seed 0's model trained as `--budget full` trains it, but in PRECISION, with the
held-out losses (in float32) every 500 batches up to STOP, and the CPU seconds so far.

    COMPODSL_DATASETS=DIR python docs/results/chapter6/probes/precision.py time
    COMPODSL_DATASETS=DIR python docs/results/chapter6/probes/precision.py learn bf16 2000   # and fp32
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np
import torch
from common import DATA, M, full_trainer

from compodsl import cpv


def time_batches(rounds: int = 12) -> None:
    _, policy, trainer, peak = full_trainer(0, 100)
    rng = np.random.Generator(np.random.PCG64(0))
    batch = cpv.training_batch(M, DATA, rng.choice(trainer.train_idx, size=256, replace=False), rng, peak=peak)
    policy.train()

    def step(bf16: bool) -> float:
        trainer.precision = "bf16" if bf16 else "fp32"
        t = time.perf_counter()
        trainer.update(batch)
        return time.perf_counter() - t

    for bf16 in (False, True, False, True):  # warm-up
        step(bf16)
    ts: dict[bool, list[float]] = {False: [], True: []}
    for i in range(rounds):
        for bf16 in ((False, True) if i % 2 == 0 else (True, False)):  # each leads in turn
            ts[bf16].append(step(bf16))
    for bf16, name in ((False, "fp32"), (True, "bf16")):
        print(f"{name}: fastest {min(ts[bf16]) * 1e3:.1f} ms, median {statistics.median(ts[bf16]) * 1e3:.1f} ms")
    print(f"fp32 / bf16, paired median: {statistics.median(a / b for a, b in zip(ts[False], ts[True])):.3f}")


def learn(precision: str, until: int) -> None:
    _, _, trainer, _ = full_trainer(0, until, precision)
    t0 = time.process_time()
    for stop in range(500, until + 1, 500):
        trainer.run(stop)
        val = trainer.validate()
        print(f"{precision} batch {stop}: held-out " + " ".join(f"{k} {v:.3f}" for k, v in val.items())
              + f" | {time.process_time() - t0:.0f} s cpu", flush=True)


if __name__ == "__main__":
    torch.set_num_threads(1)
    if sys.argv[1] == "time":
        time_batches()
    else:
        learn(sys.argv[2], int(sys.argv[3]))
