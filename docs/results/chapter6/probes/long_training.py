"""Train CPV-Full from scratch exactly as `compodsl run specs/cpv/crafting.compo --budget full`
trains a seed (same dataset, bank seed, trainer seed, batch, learning rate), but on past the full
budget's 3,360 batches, measuring held-out losses and success on the run's own 4-skill and 1+1
episodes at each stop, and every Table 6.1 case at the last (docs/results/chapter6.md, "Why CPV
underfits": how far does more compute alone go?). A checkpoint is written at every stop.

    COMPODSL_DATASETS=DIR python docs/results/chapter6/probes/long_training.py OUT SEED STOP [STOP ...]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch
from common import PROGRAM, full_trainer, success
from safetensors.torch import save_file

from compodsl import checkpoint as ckpt


def main(out: Path, seed: int, stops: list[int]) -> None:
    torch.set_num_threads(1)
    bank, policy, trainer, peak = full_trainer(seed, max(stops))
    log = out / f"seed{seed}.jsonl"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.process_time()
    for stop in stops:
        trainer.run(stop)
        train_cpu = time.process_time() - t0
        val = trainer.validate()
        last = stop == max(stops)
        rates = success(policy, peak, seed, None if last else ["four_skills", "one_plus_one"])
        folder = out / f"seed{seed}" / f"batch{stop}"
        ckpt.save(bank, PROGRAM, folder)
        tensors, meta = trainer.state()
        save_file(tensors, str(folder / "trainer.safetensors"))
        (folder / "trainer.json").write_text(json.dumps({"trainer": meta}))
        row = {"batch": trainer.step, "held_out": {k: round(v, 4) for k, v in val.items()}, "success": rates,
               "train_cpu_s": round(train_cpu), "cpu_s": round(time.process_time() - t0)}
        with log.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]), [int(x) for x in sys.argv[3:]])
