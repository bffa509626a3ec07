"""Where along its own episodes does a trained policy's action leave the expert's? For a finished
`compodsl run` of a reaching spec, roll out each given world's composed policy from many reset seeds,
and at every step ask the world's expert (reading the same simulator state) what it would do. Prints
the squared action error (summed over joints, as the training loss) by the fingertip's distance to the
target, and over the steps the spec's metric averages: distance, fingertip speed, and the two actions' sizes.

    MUJOCO_GL=egl python docs/results/chapter3/probes/action_error.py SPEC RUN_DIR WORLD [WORLD ...]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from common import finished_run, world_rig

from compodsl.runtime.collect import obs_tensors

SEEDS = 24
BINS = (0.0, 0.05, 0.1, 0.2, 0.4, 0.8, 10.0)


def main(spec: str, run: Path, worlds: list[str]) -> None:
    r = finished_run(spec, run)
    for w in worlds:
        env, expert, policy = world_rig(r, w)
        target = env.scene.task.target  # type: ignore[union-attr]
        fingertip = env.scene.robot.fingertip  # type: ignore[union-attr]
        horizon = env.scene.settings.horizon
        dist, err, last = [], [], []
        for seed in range(SEEDS):
            obs, _ = env.reset(seed=20_000 + seed)
            expert.reset()
            for t in range(horizon):
                with torch.no_grad():
                    a = policy(obs_tensors(obs)).numpy().ravel()
                e = expert.act()
                d = float(np.linalg.norm(env.sim.site_position(fingertip)[:2] - env.sim.element_position(target)[:2]))
                dist.append(d)
                err.append(float(((a - e) ** 2).sum()))
                if t >= horizon - r.plan.metric_last:  # the steps the spec's metric averages
                    speed = float(np.linalg.norm(env.sim.site_velocity(fingertip)[:2]))
                    last.append((d, speed, float(np.linalg.norm(a)), float(np.linalg.norm(e))))
                obs, *_ = env.step(a.astype(np.float32))
        env.close()
        dist_a, err_a = np.asarray(dist), np.asarray(err)
        cells = []
        for lo, hi in zip(BINS, BINS[1:], strict=False):
            sel = (dist_a >= lo) & (dist_a < hi)
            cells.append(f"[{lo:.2f},{hi:.2f}) {sel.mean():4.0%} {err_a[sel].mean() if sel.any() else float('nan'):.3f}")
        d, s, na, ne = np.asarray(last).mean(axis=0)
        print(f"{w:12s} error by distance: " + " | ".join(cells), flush=True)
        print(f"{'':12s} last {r.plan.metric_last} steps: distance {d:.3f} m, speed {s:.3f} m/s, |policy a| {na:.2f}, |expert a| {ne:.2f}",
              flush=True)


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]), sys.argv[3:])
