"""How precise is a run's held-out figure? The report measures each world on the spec's 4 test
positions, one episode each, so one failed episode moves a world's mean by a quarter of its error.
For a finished `compodsl run` of a reaching spec, this rolls the given worlds' composed policies out
from N other block layouts (evaluation seed 7, which `compodsl run` never uses), in lockstep, and
prints per world the mean and median final distance (the spec's metric: the mean over its last k
steps), the share of episodes over 0.15 m, and for those: the nearest block at the end (within 0.15 m;
else "none") and the target distance at steps 50, 80 and 100 (reached, then lost; or never reached).

    MUJOCO_GL=egl python docs/results/chapter3/probes/many_layouts.py SPEC RUN_DIR N WORLD [WORLD ...] [--backend B]

`--backend B` rolls the run's policies out on another backend than the one it was trained on
(session 22: since then both engines step the damped arms alike to rounding, so this changes the
images and nothing else); the figures go to `many_layouts-on-B.json`.
"""

from __future__ import annotations

import argparse
import json
import warnings
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from common import finished_run

from compodsl.runtime.collect import policy_of
from compodsl.runtime.evaluate import Actor, rollout, test_seed

EVAL_SEED = 7


def reader(env: Any, tip: str, blocks: list[str]) -> Callable[[], np.ndarray]:
    """The fingertip's (x, y), then every block's, after a step."""
    return lambda: np.array([env.sim.site_position(tip)[:2]] + [env.sim.element_position(b)[:2] for b in blocks])


def main(spec: str, run: Path, n: int, worlds: list[str], backend: str | None = None) -> None:
    r = finished_run(spec, run)
    backend = backend or r.identity["backend"]
    out = {}
    for world in worlds:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            envs = [r.program.make_env(world, backend) for _ in range(n)]
        scene = envs[0].scene
        blocks = [e.name for e in scene.elements if e.kind == "block"]
        k, tip = blocks.index(scene.task.target), scene.robot.fingertip
        act = Actor(policy=policy_of(r.setup, world, str(r.final)))
        runs = rollout(envs, act, [test_seed(EVAL_SEED, p, 0) for p in range(n)], [reader(e, tip, blocks) for e in envs])
        final, near, trend = [], [], []
        for steps in runs:
            xy = np.array(steps)  # (T, 1 + blocks, 2)
            dist = np.linalg.norm(xy[:, 1:] - xy[:, :1], axis=-1)  # (T, blocks)
            end = dist[-r.plan.metric_last:].mean(axis=0)
            final.append(float(end[k]))
            near.append(blocks[int(end.argmin())] if end.min() < 0.15 else "none")
            trend.append([round(float(dist[t, k]), 3) for t in (49, 79, len(dist) - 1)])
        d = np.array(final)
        bad = d > 0.15
        out[world] = {"mean": round(float(d.mean()), 3), "median": round(float(np.median(d)), 3),
                      "sd": round(float(d.std(ddof=1)), 3), "over_0.15": round(float(bad.mean()), 3),
                      "failures_end_near": dict(Counter(b for b, f in zip(near, bad, strict=True) if f)),
                      "failures_at_50_80_100": [t for t, f in zip(trend, bad, strict=True) if f]}
        print(world, {key: v for key, v in out[world].items() if key != "failures_at_50_80_100"}, flush=True)
    name = "many_layouts.json" if backend == r.identity["backend"] else f"many_layouts-on-{backend}.json"
    (run / name).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="A finished reaching run's held-out figure on N other layouts.")
    ap.add_argument("spec")
    ap.add_argument("run", type=Path)
    ap.add_argument("n", type=int)
    ap.add_argument("worlds", nargs="+")
    ap.add_argument("--backend", help="roll the policies out on this backend instead of the run's own")
    a = ap.parse_args()
    main(a.spec, a.run, a.n, a.worlds, a.backend)
