"""Is the image task module's error perception or control? For a finished `compodsl run` of
`reach_colors`, drive each given world with its expert from many reset seeds and record, at several
steps, the task module's spatial-softmax feature points, its bottleneck output z, the target block's
true position and the fingertip's. A ridge regression fitted on the first 3/4 of the seeds and tested
on the rest says how well the target can be read off (RMSE, m): from the feature points (what the
convolutions found), and the target-to-fingertip offset from z (what the robot module is handed).

    MUJOCO_GL=egl python docs/results/chapter3/probes/decode_target.py SPEC RUN_DIR WORLD [WORLD ...]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from common import finished_run, world_rig

from compodsl.lower.layers import SpatialSoftmax
from compodsl.runtime.collect import obs_tensors

SEEDS = 200
STEPS = (0, 5, 10, 20, 40, 70, 99)
NEAR = 0.25  # m, fingertip to target: where the arm may cover the block in the image
CROWDED = 0.35  # m, another block this close to the target: does a neighbour pull the feature points?


def ridge_errors(x: np.ndarray, y: np.ndarray, split: int, lam: float = 1e-3) -> np.ndarray:
    """Each test row's error of a ridge regression fitted on the rows before `split`."""
    a = np.hstack([x, np.ones((len(x), 1))])
    w = np.linalg.solve(a[:split].T @ a[:split] + lam * np.eye(a.shape[1]), a[:split].T @ y[:split])
    return np.linalg.norm(a[split:] @ w - y[split:], axis=1)


def rms(e: np.ndarray) -> float:
    return float(np.sqrt((e**2).mean())) if len(e) else float("nan")


def main(spec: str, run: Path, worlds: list[str]) -> None:
    r = finished_run(spec, run)
    seen: dict[str, torch.Tensor] = {}  # the hooks' latest outputs
    for w in worlds:
        env, expert, policy = world_rig(r, w)
        task = policy.part("task")
        softmax = next(m for m in task.modules() if isinstance(m, SpatialSoftmax))
        hooks = [softmax.register_forward_hook(lambda _m, _i, out: seen.__setitem__("fp", out.detach())),
                 task.register_forward_hook(lambda _m, _i, out: seen.__setitem__("z", out.detach()))]
        target = env.scene.task.target  # type: ignore[union-attr]
        others = [e.name for e in env.scene.elements if e.kind == "block" and e.name != target]
        rows: dict[str, list[np.ndarray]] = {"fp": [], "z": [], "target": [], "ee": [], "neighbour": []}
        for seed in range(SEEDS):
            obs, _ = env.reset(seed=10_000 + seed)
            expert.reset()
            for t in range(max(STEPS) + 1):
                if t in STEPS:
                    with torch.no_grad():
                        policy(obs_tensors(obs))
                    rows["fp"].append(seen["fp"].numpy().ravel())
                    rows["z"].append(seen["z"].numpy().ravel())
                    rows["target"].append(env.sim.element_position(target)[:2])
                    rows["ee"].append(np.asarray(obs["ee"], dtype=np.float64).ravel()[:2])
                    rows["neighbour"].append(np.array([min(np.linalg.norm(env.sim.element_position(o)[:2]
                                                                          - rows["target"][-1]) for o in others)]))
                obs, *_ = env.step(expert.act().astype(np.float32))
        for h in hooks:
            h.remove()
        env.close()
        fp, z, tgt, ee = (np.asarray(rows[k], dtype=np.float64) for k in ("fp", "z", "target", "ee"))
        split = len(STEPS) * SEEDS * 3 // 4
        spread = float(np.sqrt(((tgt[split:] - tgt[:split].mean(0)) ** 2).sum(1).mean()))
        near = np.linalg.norm(tgt - ee, axis=1)[split:] < NEAR
        crowded = np.asarray(rows["neighbour"]).ravel()[split:] < CROWDED
        e_fp, e_z = ridge_errors(fp, tgt, split), ridge_errors(z, tgt - ee, split)
        print(f"{w:12s} target from feature points {rms(e_fp):.3f} m (fingertip within {NEAR} m: "
              f"{rms(e_fp[near]):.3f}, farther: {rms(e_fp[~near]):.3f}; another block within {CROWDED} m: "
              f"{rms(e_fp[crowded]):.3f} in {int(crowded.sum())} rows, none: {rms(e_fp[~crowded]):.3f})   "
              f"target-ee from z {rms(e_z):.3f} m   (target from nothing {spread:.3f} m)", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]), sys.argv[3:])
