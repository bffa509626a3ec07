"""Crafting transitions, twice: vectorised over a batch and for one env.

`step_batch` advances every env of a `GridState` at once with array ops;
`step_one` is the plain scalar reading of the same rules (the single
Gymnasium env uses it, the tests check the two agree step for step). Both
read only the `GridModel` tables:

- a move into a cell out of bounds does nothing; into a cell holding kind e
  while holding h fires rule `result[e, h]` if there is one (the object
  becomes another kind or is removed; hunger may be set), and the agent then
  enters unless what is left there is blocking;
- pickup takes the kind under the agent if it is pickable and the hand is
  empty; drop puts the held object down if the cell under the agent is free.

Each returns the id of the rule that fired (-1 for none), per env.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from compodsl_grid.state import GridState
from compodsl_grid.world import DOWN, DROP, LEFT, MOVES, NO_RULE, PICKUP, RIGHT, UP, GridModel


def step_batch(model: GridModel, s: GridState, actions: NDArray[np.int64]) -> NDArray[np.int16]:
    """Advance every env by its action, in place; the fired rule ids."""
    n = len(s)
    b = np.arange(n)
    a = np.asarray(actions, np.int64)
    fired = np.full(n, -1, np.int16)
    # Moves.
    target = s.agent + MOVES[a]
    inside = (a < PICKUP) & (target[:, 0] >= 0) & (target[:, 0] < model.rows) & (target[:, 1] >= 0) \
        & (target[:, 1] < model.cols)
    tr = np.where(inside, target[:, 0], s.agent[:, 0]).astype(np.int64)
    tc = np.where(inside, target[:, 1], s.agent[:, 1]).astype(np.int64)
    entered = s.cells[b, tr, tc].astype(np.int64)
    held = s.held.astype(np.int64)
    res = model.result[entered, held]
    fires = inside & (entered > 0) & (res != NO_RULE)
    after = np.where(fires, res, entered)
    if fires.any():
        i = b[fires]
        fired[i] = model.rule_id[entered[i], held[i]]
        s.cells[i, tr[i], tc[i]] = after[i]
        np.subtract.at(s.counts, (i, entered[i]), 1)
        np.add.at(s.counts, (i, after[i]), 1)
        s.counts[:, 0] = 0
        h = model.hunger_set[entered[i], held[i]]
        fed = ~np.isnan(h)
        s.hunger[i[fed]] = h[fed]
    moves = inside & ~model.blocking[after]
    s.agent[moves, 0] = tr[moves]
    s.agent[moves, 1] = tc[moves]
    # Pickup and drop act on the cell under the agent.
    ar, ac = s.agent[:, 0].astype(np.int64), s.agent[:, 1].astype(np.int64)
    under = s.cells[b, ar, ac].astype(np.int64)
    pick = (a == PICKUP) & (s.held == 0) & model.pickable[under]
    drop = (a == DROP) & (s.held > 0) & (under == 0)
    if pick.any():
        s.held[pick] = under[pick]
        s.cells[b[pick], ar[pick], ac[pick]] = 0
    if drop.any():
        s.cells[b[drop], ar[drop], ac[drop]] = s.held[drop]
        s.held[drop] = 0
    return fired


_DELTA = {UP: (-1, 0), DOWN: (1, 0), LEFT: (0, -1), RIGHT: (0, 1)}


def step_one(model: GridModel, s: GridState, action: int, b: int = 0) -> int:
    """Advance env `b` of `s` by one action, in place, with scalar code; the fired rule id."""
    cells, counts = s.cells[b], s.counts[b]
    r, c = int(s.agent[b, 0]), int(s.agent[b, 1])
    held = int(s.held[b])
    fired = -1
    if action in _DELTA:
        dr, dc = _DELTA[action]
        nr, nc = r + dr, c + dc
        if 0 <= nr < model.rows and 0 <= nc < model.cols:
            entered = int(cells[nr, nc])
            after = entered
            if entered:
                res = int(model.result[entered, held])
                if res != NO_RULE:
                    fired = int(model.rule_id[entered, held])
                    after = res
                    cells[nr, nc] = after
                    counts[entered] -= 1
                    if after:
                        counts[after] += 1
                    hunger = float(model.hunger_set[entered, held])
                    if hunger == hunger:  # not NaN
                        s.hunger[b] = hunger
            if not model.blocking[after]:
                s.agent[b] = (nr, nc)
    elif action == PICKUP:
        under = int(cells[r, c])
        if held == 0 and under and model.pickable[under]:
            s.held[b] = under
            cells[r, c] = 0
    elif action == DROP:
        if held and cells[r, c] == 0:
            cells[r, c] = held
            s.held[b] = 0
    elif not 0 <= action <= DROP:
        raise ValueError(f"action {action} is not one of 0..{DROP}")
    return fired


__all__ = ["DOWN", "DROP", "LEFT", "PICKUP", "RIGHT", "UP", "step_batch", "step_one"]
