"""How far apart the two renderers draw the same states (session 22). Since session 22 both engines
step the damped arms alike to rounding, so one action sequence gives the same states in both; this
drives a world with random torques for 30 steps from each of seeds 0-5 in MuJoCo and PyBullet
and prints the mean absolute difference per pixel (0-255, averaged over RGB), per element over
the pixels both segmentations give it, and how many pixels the segmentations disagree on.

    MUJOCO_GL=egl python docs/results/chapter3/probes/image_difference.py SPEC WORLD
"""

from __future__ import annotations

import sys
import warnings

import numpy as np

import compodsl


def main(spec: str, world: str) -> None:
    program = compodsl.compile(spec)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mj, pb = program.make_env(world, "mujoco"), program.make_env(world, "pybullet")
    names = ["background"] + [e.name for e in pb.scene.elements]
    cam = pb.scene.cameras[0]
    rng = np.random.default_rng(0)
    per_frame, per_element, disagree = [], {}, []
    for seed in range(6):
        a, _ = mj.reset(seed=seed)
        b, _ = pb.reset(seed=seed)
        for _ in range(30):
            act = rng.uniform(-1, 1, mj.action_space.shape).astype(np.float32)
            a, *_ = mj.step(act)
            b, *_ = pb.step(act)
        np.testing.assert_allclose(mj.sim.qpos(), pb.sim.qpos(), atol=1e-9)  # the same state
        diff = np.abs(np.asarray(a["image"]).astype(int) - np.asarray(b["image"]).astype(int)).mean(-1)
        sa, sb = mj.sim.segmentation(cam), pb.sim.segmentation(cam)
        per_frame.append(diff.mean())
        disagree.append(int((sa != sb).sum()))
        for k in np.unique(sb):
            m = (sb == k) & (sa == sb)
            per_element.setdefault(names[k], []).append(diff[m].mean())
    print(f"{world}: mean |difference| per pixel {np.mean(per_frame):.2f} grey levels; "
          f"pixels whose element differs: {np.mean(disagree):.2f} per {cam.width}x{cam.height} frame")
    for name, v in per_element.items():
        print(f"  {name}: {np.mean(v):.1f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
