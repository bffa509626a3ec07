"""What two finished `compodsl run`s of the same spec and seed learnt from, side by side: their
expert round's demonstrations (`data/round0`, one .npz per world; the same reset seeds, so episode
for episode the same layouts), per world: the mean joint-angle and joint-velocity difference, the
expert actions' difference relative to their size, and the images' mean absolute difference (grey
levels, 0-255) and mean brightness. Run on a mujoco and a pybullet run, it separates what the
backends' experts do (labels, states) from what their renderers draw (images).

    python docs/results/chapter3/probes/compare_data.py RUN_A RUN_B [WORLD ...]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from compodsl.runtime import files


def main(a: Path, b: Path, worlds: list[str]) -> None:
    names = worlds or sorted(p.stem.replace("__", "/") for p in (a / "data" / "round0").glob("*.npz"))
    for w in names:
        x, y = (files.read_arrays(r / "data" / "round0" / f"{w.replace('/', '__')}.npz") for r in (a, b))
        assert (x["episode"] == y["episode"]).all(), f"{w}: the runs' episodes differ"
        dq = np.abs(x["obs.qpos"] - y["obs.qpos"]).mean()
        dqd = np.abs(x["obs.qvel"] - y["obs.qvel"]).mean()
        da = np.abs(x["action"] - y["action"]).mean() / np.abs(x["action"]).mean()
        line = f"{w:14s} |dq| {dq:.4f} rad  |dqd| {dqd:.4f} rad/s  |da|/|a| {da:.3f}"
        if "obs.image" in x:
            xi, yi = x["obs.image"].astype(np.int16), y["obs.image"].astype(np.int16)
            line += (f"  image |d| {np.abs(xi - yi).mean():.2f}  brightness {xi.mean():.1f} / {yi.mean():.1f}"
                     f"  pixels > 30 apart {(np.abs(xi - yi).mean(axis=-1) > 30).mean():.3f}")
        print(line, flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3:])
