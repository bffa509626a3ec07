"""The crafting expert (thesis §6.5, "a planning algorithm"): shortest paths,
skill by skill, derived from the world's rules.

Takes a compiled grid world (`compodsl_grid.GridModel`) and a task (skills
from `compodsl.sequences`) and produces demonstrations. For each skill the
planner finds the rule whose effect makes the skill's count tests hold
(`count(tree) decreases` <- `axe_chops_tree`); the rule's `holding` is the
tool and its `enter` the target. Then, closed loop: drop the held item if it
is not the tool, fetch the tool, go to the nearest target. Paths are shortest
under a cost that forbids blocked cells and makes a cell whose entry would
fire another rule (a side effect: eating bread on the way) very expensive.
With `noise`, that share of actions is uniformly random; a demonstration is
kept only if every skill completes, in order, by its own rule and no other
rule fired (so its count changes are exactly the task's).
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from compodsl_grid.dynamics import step_one
from compodsl_grid.state import GridState, reset_state
from compodsl_grid.world import ACTIONS, DOWN, DROP, LEFT, NO_RULE, PICKUP, RIGHT, UP, GridModel, Rule

from compodsl.errors import CompoError, Diagnostic
from compodsl.sequences import Skill, Task, progress

SIDE_EFFECT_COST = 1000  # a detour of up to this many steps beats firing another rule
_STEPS = ((UP, -1, 0), (DOWN, 1, 0), (LEFT, 0, -1), (RIGHT, 0, 1))


class PlanError(CompoError):
    stage = "planner"


def skill_rule(model: GridModel, skill: Skill) -> Rule:
    """The first rule whose single firing makes all of `skill`'s count tests hold."""
    k1 = model.n_kinds + 1
    for rule in model.rules:
        before = np.zeros(k1, np.int64)
        after = np.zeros(k1, np.int64)
        after[rule.enter] -= 1
        after[rule.becomes] += 1
        after[0] = 0
        if bool(skill.holds(before, after, model.kinds)):
            return rule
    raise PlanError(Diagnostic("E631", f"no rule of the crafting world achieves skill `{skill.name}`", skill.span,
                               "add a `rule` whose effect makes its success test hold, and list it in the "
                               "grid_world's `rules`"))


def min_counts(model: GridModel, task: Task) -> npt.NDArray[np.int64]:
    """Objects a world needs for `task`: one target per skill, each tool once."""
    need = np.zeros(model.n_kinds + 1, np.int64)
    tools = set()
    for sk in task:
        r = skill_rule(model, sk)
        need[r.enter] += 1
        if r.holding is not None:
            tools.add(r.holding)
    for t in tools:
        need[t] = max(need[t], 1)
    return need


@dataclass
class Demo:
    """One rollout of the expert: states[0..T], actions[0..T-1]."""

    task: Task
    states: GridState  # T + 1 states as a batch
    actions: npt.NDArray[np.int8]
    fired: npt.NDArray[np.int16]
    completed: int  # skills completed in order
    clean: bool  # only the skills' own rules fired, each once

    @property
    def success(self) -> bool:
        return self.completed == len(self.task) and self.clean

    def __len__(self) -> int:
        return int(self.actions.shape[0])


class Expert:
    """Closed-loop planner for one task in one world (env 0 of a GridState)."""

    def __init__(self, model: GridModel, task: Task) -> None:
        self.model = model
        self.task = task
        self.rules = [skill_rule(model, s) for s in task]
        self._path: list[int] = []

    def act(self, s: GridState, skill: int) -> int | None:
        """The next action for skill number `skill`, or None if it cannot be done."""
        if not self._path:
            self._path = self._plan(s, self.rules[skill])
            if not self._path:
                return None
        return self._path[0]

    def executed(self, action: int) -> None:
        """Tell the planner which action ran; a different one (noise) drops the plan."""
        if self._path and self._path[0] == action:
            self._path.pop(0)
        else:
            self._path = []

    def _plan(self, s: GridState, rule: Rule) -> list[int]:
        m = self.model
        cells = s.cells[0]
        held = int(s.held[0])
        r, c = int(s.agent[0, 0]), int(s.agent[0, 1])
        tool = rule.holding
        if tool is not None and held != tool:
            if held:  # put the wrong thing down on a free cell
                if cells[r, c] == 0:
                    return [DROP]
                return _path_to(m, cells, held, (r, c), cells == 0, enter=False) + [DROP]
            if m.pickable[cells[r, c]] and cells[r, c] == tool:
                return [PICKUP]
            path = _path_to(m, cells, held, (r, c), cells == tool, enter=False)
            return path + [PICKUP] if path else []
        goal = cells == rule.enter
        goal[r, c] = False  # a rule fires on entering, not on standing
        path = _path_to(m, cells, held, (r, c), goal, enter=True)
        if path or not (cells[r, c] == rule.enter):
            return path
        # The only target is under the agent: step off, then plan back in.
        for a, dr, dc in _STEPS:
            nr, nc = r + dr, c + dc
            if 0 <= nr < m.rows and 0 <= nc < m.cols and _cost(m, int(cells[nr, nc]), held) == 1:
                return [a]
        return []


def _cost(m: GridModel, kind: int, held: int) -> int | None:
    """Cost of entering a cell of `kind` on the way (None: the agent cannot)."""
    if kind == 0:
        return 1
    res = int(m.result[kind, held])
    if res == NO_RULE:
        return None if m.blocking[kind] else 1
    return None if m.blocking[res] else 1 + SIDE_EFFECT_COST


def _path_to(m: GridModel, cells: npt.NDArray[np.int8], held: int, start: tuple[int, int],
             goal: npt.NDArray[np.bool_], enter: bool) -> list[int]:
    """Cheapest moves from `start` to any goal cell (Dijkstra on the grid).
    With `enter`, the last move enters the goal (firing its rule); else the
    agent must be able to stand on it. Empty if no goal is reachable."""
    if not goal.any():
        return []
    rows, cols = m.rows, m.cols
    dist = {start: 0}
    back: dict[tuple[int, int], tuple[tuple[int, int], int]] = {}
    heap = [(0, start)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > dist[(r, c)]:
            continue
        if goal[r, c] and (r, c) != start:
            actions = []
            node = (r, c)
            while node != start:
                node, a = back[node]
                actions.append(a)
            return actions[::-1]
        for a, dr, dc in _STEPS:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < rows and 0 <= nc < cols):
                continue
            kind = int(cells[nr, nc])
            if goal[nr, nc] and enter:
                step: int | None = 1
            else:
                step = _cost(m, kind, held)
            if step is None:
                continue
            nd = d + step
            if nd < dist.get((nr, nc), 1 << 30):
                dist[(nr, nc)] = nd
                back[(nr, nc)] = ((r, c), a)
                heapq.heappush(heap, (nd, (nr, nc)))
    return []


def demonstrate(model: GridModel, task: Task, start: GridState, rng: np.random.Generator,
                noise: float = 0.0, steps_per_skill: int = 80) -> Demo:
    """Roll the expert out from `start` (one env; not modified)."""
    s = start.copy()
    expert = Expert(model, task)
    wanted = [model.rules.index(r) for r in expert.rules]
    states = [s.copy()]
    actions: list[int] = []
    fired: list[int] = []
    done, skill_start = 0, s.counts[0].copy()
    n_actions = len(ACTIONS)
    for _ in range(steps_per_skill * max(1, len(task))):
        if done == len(task):
            break
        planned = expert.act(s, done)
        if planned is None:
            break
        a = int(rng.integers(n_actions)) if noise > 0 and rng.random() < noise else planned
        expert.executed(a)
        f = step_one(model, s, a)
        actions.append(a)
        fired.append(f)
        states.append(s.copy())
        done, skill_start = progress(task, model.kinds, done, skill_start, s.counts[0])
    rules_fired = [f for f in fired if f >= 0]
    clean = rules_fired == wanted[:done]
    return Demo(task, GridState.concat(states), np.asarray(actions, np.int8), np.asarray(fired, np.int16),
                done, clean)


def solve(model: GridModel, task: Task, seed: int, noise: float = 0.0, steps_per_skill: int = 80) -> Demo:
    """A fresh world for `task` (seeded, with the objects it needs) and the expert's demo in it."""
    rng = np.random.Generator(np.random.PCG64(seed))
    start = reset_state(model, [rng], min_counts(model, task))
    return demonstrate(model, task, start, rng, noise, steps_per_skill)


def expected_changes(model: GridModel, task: Sequence[Skill]) -> dict[str, int]:
    """The count changes a clean run of `task` makes (its rules' effects summed)."""
    out: dict[str, int] = {}
    for sk in task:
        r = skill_rule(model, sk)
        for k, d in ((r.enter, -1), (r.becomes, 1)):
            if k:
                name = model.kinds[k - 1]
                out[name] = out.get(name, 0) + d
    return {k: v for k, v in out.items() if v}
