"""Continue a finished `compodsl run specs/cpv/crafting.compo --budget full` seed from its last
checkpoint (weights, Adam moments, sampler: `Trainer.load_state`) to more batches, measuring the
held-out losses and success on the run's own 4-skill and 1+1 episodes at each stop
(docs/results/chapter6.md, "Why CPV underfits": does the loss break through with more steps?).

    COMPODSL_DATASETS=DIR python docs/results/chapter6/probes/continue_training.py RUN_DIR SEED STOP [STOP ...]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch
from common import full_trainer, success
from safetensors.torch import load_file

from compodsl import checkpoint as ckpt


def main(run: Path, seed: int, stops: list[int]) -> None:
    torch.set_num_threads(1)
    bank, policy, trainer, peak = full_trainer(seed, max(stops))
    latest = run / "train" / f"seed{seed}" / "latest"
    ckpt.load(bank, latest)
    trainer.load_state(load_file(str(latest / "trainer.safetensors")),
                       json.loads((latest / "trainer.json").read_text())["trainer"])
    print(f"resumed seed {seed} at batch {trainer.step}", flush=True)
    for stop in stops:
        t0 = time.process_time()
        trainer.run(stop)
        val = trainer.validate()
        rates = success(policy, peak, seed, ["four_skills", "one_plus_one"])
        print(f"batch {trainer.step}: held-out " + " ".join(f"{k} {v:.3f}" for k, v in val.items())
              + " | " + ", ".join(f"{k} {v:.0f}%" for k, v in rates.items())
              + f" | {time.process_time() - t0:.0f} s cpu", flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]), [int(x) for x in sys.argv[3:]])
