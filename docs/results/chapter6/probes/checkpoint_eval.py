"""A trained CPV-Full run at test (docs/results/chapter6.md, "Why CPV underfits"): success on ONE
skill (horizon 40), on 4 skills and on 1+1, sampling at temperatures 1, 0.5 and 0.25.

    python docs/results/chapter6/probes/checkpoint_eval.py RUN_DIR [SEED]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from compodsl_grid import compile_world

from compodsl import checkpoint as ckpt
from compodsl import cpv
from compodsl.program import compile
from compodsl.sequences import SequenceSetting, TaskProgram

ROOT = Path(__file__).resolve().parents[4]


def main(run: Path, seed: int) -> None:
    torch.set_num_threads(1)
    prog = compile(ROOT / "specs" / "cpv" / "crafting.compo")
    world, tp, peak = compile_world(prog.spec), TaskProgram.from_spec(prog.spec), cpv.image_peak(prog.spec)
    bank = prog.new_bank(seed)
    ckpt.load(bank, run / "train" / f"seed{seed}" / "final")
    policy = cpv.PlanPolicy(prog, bank=bank)
    policy.eval()

    def actor(temperature: float) -> cpv.Actor:
        gen = torch.Generator().manual_seed(seed)

        def act(batch: cpv.Batch, states: object, live: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                p = torch.softmax(policy(batch, "sum") / temperature, -1)
            return torch.multinomial(p, 1, generator=gen)[:, 0].numpy().astype(np.int64)
        return act

    cases = {s.name: s for s in tp.settings}
    chosen = [SequenceSetting("one_skill", tp.families["craft.one"], 40, 100), cases["four_skills"],
              cases["one_plus_one"]]
    for t in (1.0, 0.5, 0.25):
        row = []
        for i, c in enumerate(chosen):
            eps = cpv.episodes(world, c, 100, seed=10_000 + seed + 100 * i)
            row.append(f"{c.name} {100 * cpv.rollout(world, eps, actor(t), c.horizon, peak).mean():.0f}%")
        print(f"temperature {t}: " + ", ".join(row), flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 0)
