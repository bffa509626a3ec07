"""The push expert (`push_waypoints`, as each spec sets it) on the six push worlds: `visual_manipulation`'s
three `push` worlds and `manipulation`'s three `block` worlds. Per world: the block's mean start error, the
mean and max of its error over the last 5 of the horizon, and how many seeds end within 0.05 / 0.1 m
(docs/results/chapter3.md, Part 2, "Session 9").

    MUJOCO_GL=egl python docs/results/chapter3/probes/push_expert.py [--backend pybullet] [--seeds 2000 16] [--steps 200]
"""

from __future__ import annotations

import argparse

import numpy as np

import compodsl
from compodsl.runtime.experts import build_expert
from compodsl.runtime.plan import make_plan

SPECS = ("specs/modular/visual_manipulation.compo", "specs/modular/manipulation.compo")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--backend", default="mujoco")
    ap.add_argument("--seeds", type=int, nargs=2, default=(1000, 8), metavar=("FIRST", "COUNT"))
    ap.add_argument("--steps", type=int, default=None, help="steps per episode (default: the spec's horizon)")
    args = ap.parse_args()
    first, count = args.seeds
    means = []
    for spec in SPECS:
        program = compodsl.compile(spec)
        plan = make_plan(program, "full")
        for world in program.worlds:
            if world.value("task") not in ("push", "block"):
                continue
            choice, env = plan.expert_for(program, world), program.make_env(world.name, args.backend)
            steps = args.steps or env.scene.settings.horizon
            finals, starts = [], []
            for seed in range(first, first + count):
                env.reset(seed=seed)
                expert = build_expert(choice.kind, choice.params, env.scene, env.sim)
                expert.reset()
                errors = [env.step(expert.act().astype(np.float32))[4]["cost"]["task"] for _ in range(steps)]
                starts.append(errors[0])
                finals.append(float(np.mean(errors[-5:])))
            env.close()
            means.append(float(np.mean(finals)))
            print(f"{world.name:12s} start {np.mean(starts):.3f}  final mean {np.mean(finals):.3f} max {max(finals):.3f}"
                  f"  <= 0.05: {sum(f <= 0.05 for f in finals)}/{count}  <= 0.1: {sum(f <= 0.1 for f in finals)}/{count}")
    print(f"{args.backend}, seeds {first}-{first + count - 1}: mean over the six worlds {np.mean(means):.3f}")


if __name__ == "__main__":
    main()
