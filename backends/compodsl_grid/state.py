"""Grid states as arrays over a batch of envs, seeded layouts, and rendering.

A crafting state is four arrays: `cells[b, r, c]` (the kind lying in each cell,
0 = empty; a carried object is not in `cells`), `agent[b] = (row, col)`,
`held[b]` (the carried kind, 0 = empty hand) and `hunger[b]`; `counts[b, k]`
(objects of kind k, carried ones included) is kept alongside because every
success test reads it. Rendering turns a batch of states into the 33x30x3
images of the thesis in one pass of array indexing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from compodsl_grid.world import GridModel


@dataclass
class GridState:
    """A batch of crafting states (the leading axis is the env)."""

    cells: NDArray[np.int8]  # [B, R, C]
    agent: NDArray[np.int16]  # [B, 2]
    held: NDArray[np.int8]  # [B]
    hunger: NDArray[np.float32]  # [B]
    counts: NDArray[np.int16]  # [B, K + 1]

    @classmethod
    def empty(cls, model: GridModel, n: int) -> GridState:
        return cls(
            cells=np.zeros((n, model.rows, model.cols), np.int8), agent=np.zeros((n, 2), np.int16),
            held=np.zeros(n, np.int8), hunger=np.full(n, model.hunger0, np.float32),
            counts=np.zeros((n, model.n_kinds + 1), np.int16),
        )

    def __len__(self) -> int:
        return int(self.held.shape[0])

    def take(self, index: NDArray[np.int64] | slice | list[int]) -> GridState:
        """A copy of some envs' states."""
        return GridState(self.cells[index].copy(), self.agent[index].copy(), self.held[index].copy(),
                         self.hunger[index].copy(), self.counts[index].copy())

    def put(self, index: NDArray[np.int64] | slice | list[int], other: GridState) -> None:
        self.cells[index], self.agent[index], self.held[index] = other.cells, other.agent, other.held
        self.hunger[index], self.counts[index] = other.hunger, other.counts

    def copy(self) -> GridState:
        return self.take(slice(None))

    @classmethod
    def concat(cls, states: list[GridState]) -> GridState:
        return cls(*(np.concatenate([getattr(s, f) for s in states]) for f in
                     ("cells", "agent", "held", "hunger", "counts")))


def recount(model: GridModel, cells: NDArray[np.int8], held: NDArray[np.int8]) -> NDArray[np.int16]:
    """Object counts from scratch (the steppers keep them incrementally)."""
    n = cells.shape[0]
    k = model.n_kinds + 1
    flat = cells.reshape(n, -1).astype(np.int64) + (np.arange(n) * k)[:, None]
    counts = np.bincount(flat.ravel(), minlength=n * k).reshape(n, k)
    counts[np.arange(n), held.astype(np.int64)] += 1
    counts[:, 0] = 0
    return counts.astype(np.int16)


def sample_layout(model: GridModel, rng: np.random.Generator,
                  min_counts: NDArray[np.int64] | None = None) -> tuple[NDArray[np.int8], tuple[int, int]]:
    """One seeded reset: 15-24 objects (the world's `objects` range), at least
    `min_count` of each kind (raised to `min_counts` where a task needs more),
    the rest drawn by weight; every object and the agent on its own cell.
    If the world asks for `reachable` layouts, draws again (from the same
    generator, so still seeded) until every object can be reached."""
    for _ in range(MAX_REDRAWS):
        cells, agent = _draw_layout(model, rng, min_counts)
        if not model.reachable or all_reachable(model, cells, agent):
            break
    return cells, agent


MAX_REDRAWS = 1000


def _draw_layout(model: GridModel, rng: np.random.Generator,
                 min_counts: NDArray[np.int64] | None) -> tuple[NDArray[np.int8], tuple[int, int]]:
    lo, hi = model.objects
    n = int(rng.integers(lo, hi + 1))
    mins = model.min_count if min_counts is None else np.maximum(model.min_count, min_counts)
    kinds = np.repeat(np.arange(model.n_kinds + 1), mins)
    extra = n - len(kinds)
    if extra > 0:
        kinds = np.concatenate([kinds, rng.choice(model.n_kinds + 1, size=extra, p=model.weight)])
    cells_n = model.rows * model.cols
    if len(kinds) + 1 > cells_n:
        raise ValueError(f"{len(kinds)} objects and the agent do not fit in {cells_n} cells")
    where = rng.permutation(cells_n)[: len(kinds) + 1]
    cells = np.zeros(cells_n, np.int8)
    cells[where[1:]] = kinds
    r, c = divmod(int(where[0]), model.cols)
    return cells.reshape(model.rows, model.cols), (r, c)


def all_reachable(model: GridModel, cells: NDArray[np.int8], agent: tuple[int, int]) -> bool:
    """Can an empty-handed agent walk onto every non-blocking object and next
    to every blocking one? (Flood fill over the non-blocking cells.)"""
    R, C = cells.shape
    open_ = ~model.blocking[cells.astype(np.int64)]
    seen = np.zeros((R, C), bool)
    stack = [agent]
    seen[agent] = True
    while stack:
        r, c = stack.pop()
        for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if 0 <= nr < R and 0 <= nc < C and not seen[nr, nc] and open_[nr, nc]:
                seen[nr, nc] = True
                stack.append((nr, nc))
    near = seen.copy()
    near[1:] |= seen[:-1]
    near[:-1] |= seen[1:]
    near[:, 1:] |= seen[:, :-1]
    near[:, :-1] |= seen[:, 1:]
    objects = cells > 0
    return bool(np.all(seen[objects & open_]) and np.all(near[objects & ~open_]))


def reset_state(model: GridModel, rngs: list[np.random.Generator],
                min_counts: NDArray[np.int64] | None = None) -> GridState:
    """A batch of fresh states, one seeded layout per generator."""
    s = GridState.empty(model, len(rngs))
    for b, rng in enumerate(rngs):
        cells, (r, c) = sample_layout(model, rng, min_counts)
        s.cells[b] = cells
        s.agent[b] = (r, c)
    s.counts[:] = recount(model, s.cells, s.held)
    return s


def render(model: GridModel, state: GridState) -> NDArray[np.uint8]:
    """Images [B, (R + 1) * cell, C * cell, 3] uint8: the kinds' sprites added
    per cell (a carried object is drawn under the agent), then the status row:
    hunger in the red channel of its first cell, a white second cell while
    something is held (authors' `get_obs`, rgb mode).

    Only the agent's cell can hold more than one sprite, so every other cell
    is a lookup into a table of finished uint8 sprites; the agent's cells are
    summed in float and clipped."""
    n, R, C = state.cells.shape
    p = model.cell
    img = np.empty((n, R + 1, p, C, p, 3), np.uint8)
    img[:, :R] = model.sprites_u8[state.cells.astype(np.intp)].transpose(0, 1, 3, 2, 4, 5)
    img[:, R:] = 0
    img = img.reshape(n, (R + 1) * p, C * p, 3)
    b = np.arange(n)
    ar, ac = state.agent[:, 0].astype(np.intp), state.agent[:, 1].astype(np.intp)
    sp = model.sprites
    here = sp[state.cells[b, ar, ac].astype(np.intp)] + sp[state.held.astype(np.intp)] + sp[model.n_kinds + 1]
    rows = (ar * p)[:, None] + np.arange(p)  # [B, p]
    cols = (ac * p)[:, None] + np.arange(p)
    img[b[:, None, None], rows[:, :, None], cols[:, None, :]] = _to_u8(here)
    img[:, R * p:, :p, 0] = _to_u8(state.hunger)[:, None, None]
    img[:, R * p:, p:2 * p, :] = np.where(state.held > 0, 255, 0).astype(np.uint8)[:, None, None, None]
    return img


def _to_u8(x: NDArray[np.floating]) -> NDArray[np.uint8]:
    return (np.clip(x, 0.0, 1.0) * 255).astype(np.uint8)
