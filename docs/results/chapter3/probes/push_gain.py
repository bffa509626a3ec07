"""The push expert of `visual_manipulation` at other gains, on its three push worlds (MuJoCo, reset seeds
1000-1011): the block's final error (mean of the last 5 of 100 steps) and how many seeds end within 0.05 m,
and what the labels would be like to learn: their second moment, the fraction of saturated torques and the
mean squared step-to-step change (docs/results/chapter3.md, Table 3.2, session 10).

    MUJOCO_GL=egl python docs/results/chapter3/probes/push_gain.py 48 24 16 8
"""

from __future__ import annotations

import sys
import warnings

import numpy as np

import compodsl
from compodsl.runtime.experts import build_expert
from compodsl.runtime.plan import make_plan

SPEC = "specs/modular/visual_manipulation.compo"
SEEDS = range(1000, 1012)


def main(gains: list[float]) -> None:
    program = compodsl.compile(SPEC)
    plan = make_plan(program, "full")
    for gain in gains:
        row = []
        for name in ("arm3/push", "arm3s/push", "arm4/push"):
            choice = plan.expert_for(program, program.world(name))
            params = choice.params.model_copy(update={"gain": gain})
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                env = program.make_env(name, "mujoco")
            finals, moment, saturated, jumps = [], [], [], []
            for seed in SEEDS:
                env.reset(seed=seed)
                expert = build_expert(choice.kind, params, env.scene, env.sim)
                expert.reset()
                errors, actions = [], []
                for _ in range(env.scene.settings.horizon):
                    a = expert.act().astype(np.float32)
                    actions.append(a)
                    errors.append(env.step(a)[4]["cost"]["task"])
                a = np.stack(actions)
                finals.append(float(np.mean(errors[-5:])))
                moment.append(float((a ** 2).sum(1).mean()))
                saturated.append(float((np.abs(a) > 0.995 * env.action_space.high).mean()))
                jumps.append(float((np.diff(a, axis=0) ** 2).sum(1).mean()))
            env.close()
            row.append(f"{name} {np.mean(finals):.3f} ({sum(f <= 0.05 for f in finals)}/{len(SEEDS)}) "
                       f"moment {np.mean(moment):.2f} saturated {np.mean(saturated):.2f} jump {np.mean(jumps):.2f}")
        print(f"gain {gain:g}: " + " | ".join(row), flush=True)


if __name__ == "__main__":
    main([float(g) for g in sys.argv[1:]] or [48.0])
