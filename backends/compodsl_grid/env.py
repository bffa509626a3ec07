"""Runtime envs of the grid backend: one Gymnasium env per crafting world, and
a vectorised batch of many.

`GridEnv` is a standard `gymnasium.Env` (observation: the 33x30x3 uint8
image; actions: up, down, left, right, pickup, drop) stepping one world with
the scalar rules. Given a task (a list of skills with count-change success
tests) it rewards each completed skill in order and terminates when all are
done. `VectorGrid` holds many worlds as one `GridState` and steps and renders
them all with array ops: data collection and evaluation use it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from compodsl.sequences import Skill, progress
from compodsl_grid.dynamics import step_batch, step_one
from compodsl_grid.state import GridState, render, reset_state
from compodsl_grid.world import ACTIONS, GridModel


class GridEnv(gym.Env[NDArray[np.uint8], np.int64]):
    """One crafting world as a Gymnasium env."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, model: GridModel, task: Sequence[Skill] = (), horizon: int = 160,
                 render_mode: str | None = "rgb_array") -> None:
        self.model = model
        self.task = tuple(task)
        self.horizon = horizon
        self.render_mode = render_mode
        self.observation_space = spaces.Box(0, 255, model.image_shape, np.uint8)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self.state = GridState.empty(model, 1)
        self._t = 0
        self._done_skills = 0
        self._skill_start = self.state.counts[0].copy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[NDArray[np.uint8], dict[str, Any]]:
        """`options["min_counts"]` (kind name -> count) raises the objects a task needs."""
        super().reset(seed=seed)
        mins = None
        if options and options.get("min_counts"):
            mins = np.zeros(self.model.n_kinds + 1, np.int64)
            for name, n in options["min_counts"].items():
                mins[self.model.kind(name)] = n
        self.state = reset_state(self.model, [self.np_random], mins)
        self._t = 0
        self._done_skills = 0
        self._skill_start = self.state.counts[0].copy()
        return self._obs(), self._info(-1)

    def step(self, action: np.int64 | int) -> tuple[NDArray[np.uint8], float, bool, bool, dict[str, Any]]:
        fired = step_one(self.model, self.state, int(action))
        self._t += 1
        reward = 0.0
        if self.task:
            done, start = progress(self.task, self.model.kinds, self._done_skills, self._skill_start,
                                   self.state.counts[0])
            reward = float(done - self._done_skills)
            self._done_skills, self._skill_start = done, start
        terminated = bool(self.task) and self._done_skills == len(self.task)
        truncated = not terminated and self._t >= self.horizon
        return self._obs(), reward, terminated, truncated, self._info(fired)

    def render(self) -> NDArray[np.uint8]:  # type: ignore[override]
        return self._obs()

    def _obs(self) -> NDArray[np.uint8]:
        return render(self.model, self.state)[0]

    def _info(self, fired: int) -> dict[str, Any]:
        counts = self.state.counts[0]
        return {
            "counts": {n: int(counts[k]) for k, n in enumerate(self.model.kinds, 1)},
            "rule": self.model.rules[fired].name if fired >= 0 else None,
            "skills_done": self._done_skills,
        }


class VectorGrid:
    """Many crafting worlds stepped together; state is one `GridState`."""

    def __init__(self, model: GridModel, n: int) -> None:
        self.model = model
        self.n = n
        self.state = GridState.empty(model, n)

    def reset(self, seeds: Sequence[int], min_counts: NDArray[np.int64] | None = None) -> NDArray[np.uint8]:
        """Fresh layouts for all envs, env b seeded with `seeds[b]` (the same
        seed gives `GridEnv.reset(seed=...)`'s layout)."""
        rngs = [np.random.Generator(np.random.PCG64(s)) for s in seeds]
        self.state = reset_state(self.model, rngs, min_counts)
        return self.observe()

    def step(self, actions: NDArray[np.int64]) -> tuple[NDArray[np.uint8], NDArray[np.int16]]:
        """One step of every env: images and the rule each fired (-1 for none)."""
        fired = step_batch(self.model, self.state, actions)
        return self.observe(), fired

    def observe(self) -> NDArray[np.uint8]:
        return render(self.model, self.state)
