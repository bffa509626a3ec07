"""The push expert on `visual_manipulation`'s `arm3/push` with the block's damping set to other values
(the block that does not turn, mass 0.1 kg): the block's mean final error (last 5 of 100 steps) over reset
seeds 11-18, on both engines. The spec is read, with another damping, from a temporary copy beside it that
is removed afterwards (docs/results/chapter3.md, Table 3.2, session 10).

    MUJOCO_GL=egl python docs/results/chapter3/probes/block_damping.py 0.5 1 2 3 4
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np

import compodsl
from compodsl.runtime.experts import build_expert
from compodsl.runtime.plan import make_plan

SPEC = Path(__file__).resolve().parents[4] / "specs" / "modular" / "visual_manipulation.compo"
DAMPING = "  damping = 2,\n"
WORLD = "arm3/push"


def main(dampings: list[str]) -> None:
    text = SPEC.read_text()
    assert DAMPING in text, "the spec's block damping line changed; update the probe"
    copy = SPEC.with_name("_block_damping_probe.compo")
    try:
        for damping in dampings:
            copy.write_text(text.replace(DAMPING, f"  damping = {damping},\n"))
            program = compodsl.compile(str(copy))
            choice = make_plan(program, "full").expert_for(program, program.world(WORLD))
            row = []
            for backend in ("mujoco", "pybullet"):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    env = program.make_env(WORLD, backend)
                finals = []
                for seed in range(11, 19):
                    env.reset(seed=seed)
                    expert = build_expert(choice.kind, choice.params, env.scene, env.sim)
                    expert.reset()
                    errors = [env.step(expert.act().astype(np.float32))[4]["cost"]["task"]
                              for _ in range(env.scene.settings.horizon)]
                    finals.append(float(np.mean(errors[-5:])))
                env.close()
                row.append(f"{backend} {np.mean(finals):.3f} ({sum(f <= 0.05 for f in finals)}/8)")
            print(f"damping {damping:>4s}: " + " | ".join(row), flush=True)
    finally:
        copy.unlink(missing_ok=True)


if __name__ == "__main__":
    main(sys.argv[1:] or ["2"])
