"""Rolling out the reach expert, for the tests that check where it ends."""

from __future__ import annotations

from typing import Any

import numpy as np


def expert_episode(env: Any, expert: Any, seed: int) -> tuple[list[float], float]:
    """One episode of `expert` from `env.reset(seed)`: the fingertip's distance to
    the target after every step, and how far the target lies beyond the arm's
    reach (0 when it is reachable; blocks are placed in [-1, 1]^2)."""
    tip, target = env.scene.robot.fingertip, env.scene.task.target
    env.reset(seed=seed)
    expert.reset()
    dists = []
    for _ in range(env.scene.settings.horizon):
        env.step(expert.act().astype(np.float32))
        dists.append(float(np.linalg.norm(env.sim.site_position(tip) - env.sim.element_position(target))))
    reach = sum(env.scene.robot.params.links)
    gap = max(0.0, float(np.linalg.norm(env.sim.element_position(target)[:2])) - reach)
    return dists, gap
