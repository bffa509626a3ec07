"""Where did a held-out episode end? For a finished `compodsl run`, roll the world's composed policy
out from one test position (the reset `compodsl run` evaluates it from) and print the fingertip's final
position and its distance to every block, so a failed episode's final frame is read with numbers.

    MUJOCO_GL=egl python docs/results/chapter3/probes/final_geometry.py SPEC RUN_DIR WORLD POSITION [POSITION ...]

POSITION is the report's test position (1-based).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from common import finished_run, world_rig

from compodsl.runtime.collect import stack_obs
from compodsl.runtime.evaluate import test_seed


def main(spec: str, run: Path, world: str, positions: list[int]) -> None:
    r = finished_run(spec, run)
    env, _, policy = world_rig(r, world)
    tip = env.scene.robot.fingertip
    blocks = [e.name for e in env.scene.elements if e.kind == "block"]
    for p in positions:
        obs, _ = env.reset(seed=test_seed(r.plan.evaluate.seeds[0], p - 1, 0))
        done = False
        while not done:  # the spec's horizon truncates the episode
            with torch.no_grad():
                a = policy(stack_obs([obs])).numpy()[0]
            obs, _, terminated, truncated, _ = env.step(a)
            done = terminated or truncated
        f = env.sim.site_position(tip)
        d = {b: float(np.linalg.norm(f - env.sim.element_position(b))) for b in blocks}
        print(f"{world} position {p}: fingertip ({f[0]:+.3f}, {f[1]:+.3f}); "
              + ", ".join(f"{b} {v:.3f} m" for b, v in d.items()))


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]), sys.argv[3], [int(x) for x in sys.argv[4:]])
