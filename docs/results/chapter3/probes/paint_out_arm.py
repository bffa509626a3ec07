"""Does a trained image task module read the arm? For a finished `compodsl run` of `reach_colors`, drive
each given world with its expert from the run's test positions, and at several steps feed the task
module the camera image twice: as rendered, and with the arm's pixels (by segmentation) painted in the
floor's colour. Prints, per world, how far the task module's output moves, |dz| / |z| (mean over
positions and steps). A module that found its block and ignores the arm moves little; one whose
interface reads the arm moves, and moves most for an arm it never trained with (the held-out world's).

    MUJOCO_GL=egl python docs/results/chapter3/probes/paint_out_arm.py SPEC RUN_DIR WORLD [WORLD ...]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from common import finished_run, world_rig

from compodsl.runtime.collect import obs_tensors
from compodsl.runtime.evaluate import test_seed

STEPS = (0, 5, 15, 30, 60, 99)  # where in the expert's episode the two images are compared


def task_output(policy: torch.nn.Module, obs: dict[str, np.ndarray]) -> np.ndarray:
    seen: list[torch.Tensor] = []
    hook = policy.part("task").register_forward_hook(lambda _m, _i, out: seen.append(out.detach()))
    with torch.no_grad():
        policy(obs_tensors(obs))
    hook.remove()
    return seen[0].numpy().ravel()


def main(spec: str, run: Path, worlds: list[str]) -> None:
    r = finished_run(spec, run)
    positions = r.plan.evaluate.positions
    for w in worlds:
        env, expert, policy = world_rig(r, w)
        assert env.scene.robot is not None
        names = [e.name for e in env.scene.elements]
        arm, floor = names.index(env.scene.robot.name) + 1, names.index("ground") + 1
        cam = env.scene.cameras[0]
        moved = []
        for pos in range(positions):
            obs, _ = env.reset(seed=test_seed(r.plan.evaluate.seeds[0], pos, 0))
            expert.reset()
            for t in range(max(STEPS) + 1):
                if t in STEPS:
                    seg = env.sim.segmentation(cam)
                    painted = dict(obs)
                    image = obs["image"].copy()
                    image[seg == arm] = image[seg == floor].reshape(-1, 3).mean(axis=0).astype(image.dtype)
                    painted["image"] = image
                    z, z0 = task_output(policy, obs), task_output(policy, painted)
                    moved.append(float(np.linalg.norm(z - z0) / max(np.linalg.norm(z), 1e-9)))
                obs, *_ = env.step(expert.act().astype(np.float32))
        env.close()
        print(f"{w:12s} |dz|/|z| with the arm painted out: mean {np.mean(moved):.3f}  max {np.max(moved):.3f}",
              flush=True)


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]), sys.argv[3:])
