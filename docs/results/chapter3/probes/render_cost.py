"""What drawing round visuals as meshes costs (session 21): TinyRenderer frames per second of
reach_colors arm4/black's camera with the arm's capsule links as OBJ meshes (shipped) against
Bullet's own capsule primitives, the two envs taking turns in 20 rounds of 200 frames.

    python docs/results/chapter3/probes/render_cost.py
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import compodsl_pybullet.urdf as urdf
import numpy as np

import compodsl


def frames_per_s(env: Any, n: int = 200) -> float:
    cam = env.scene.cameras[0]
    t = time.perf_counter()
    for _ in range(n):
        env.sim.render(cam)
    return n / (time.perf_counter() - t)


def main() -> None:
    program = compodsl.compile("specs/modular/reach_colors.compo")
    warnings.simplefilter("ignore")
    envs = {"mesh": program.make_env("arm4/black", "pybullet")}
    shipped, urdf.visual_mesh = urdf.visual_mesh, lambda g: None  # Bullet's primitives, as before session 21
    try:
        envs["primitive"] = program.make_env("arm4/black", "pybullet")
    finally:
        urdf.visual_mesh = shipped
    for env in envs.values():
        env.reset(seed=0)
    rates: dict[str, list[float]] = {k: [] for k in envs}
    for r in range(20):
        for k in list(envs)[::1 if r % 2 else -1]:
            rates[k].append(frames_per_s(envs[k]))
    pairs = np.array(rates["mesh"]) / np.array(rates["primitive"])
    print({k: round(max(v)) for k, v in rates.items()}, "frames/s (fastest round); mesh / primitive: fastest",
          round(max(rates["mesh"]) / max(rates["primitive"]), 3), "median of rounds", round(float(np.median(pairs)), 3))


if __name__ == "__main__":
    main()
