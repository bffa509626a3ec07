"""What colour each element of a world has in the policy's camera images, as the engines render it
(light and material included, not the spec's rgba): the mean RGB of the element's pixels, found by
segmentation, over reset seeds 0-7, and each element's distance (RGB, 0-255) from the robot. An
image task module can only tell its target from the arm as far as these differ.

    MUJOCO_GL=egl python docs/results/chapter3/probes/rendered_colours.py SPEC WORLD [WORLD ...]
"""

from __future__ import annotations

import sys
import warnings

import numpy as np

import compodsl


def main(spec: str, worlds: list[str]) -> None:
    program = compodsl.compile(spec)
    for backend in ("mujoco", "pybullet"):
        for w in worlds:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                env = program.make_env(w, backend)
            assert env.scene.robot is not None
            names = [e.name for e in env.scene.elements]
            seen: dict[str, list[np.ndarray]] = {}
            for seed in range(8):
                env.reset(seed=seed)
                cam = env.scene.cameras[0]
                rgb, seg = env.sim.render(cam), env.sim.segmentation(cam)
                for i, n in enumerate(names):
                    if (mask := seg == i + 1).any():
                        seen.setdefault(n, []).append(rgb[mask].astype(float).mean(axis=0))
            env.close()
            mean = {n: np.mean(v, axis=0) for n, v in seen.items()}
            arm = mean[env.scene.robot.name]
            print(f"{backend:9s} {w:12s} " + "  ".join(
                f"{n} {tuple(int(round(c)) for c in m)}" + ("" if n == env.scene.robot.name
                                                           else f" d={np.linalg.norm(m - arm):.0f}")
                for n, m in mean.items()), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
