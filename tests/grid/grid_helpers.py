"""Helpers for the crafting-world tests: states drawn as pictures, specs from text."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from compodsl_grid import GridModel, GridState
from compodsl_grid.state import recount

import compodsl
from compodsl import ir

ROOT = Path(__file__).resolve().parents[2]
LIBRARY = ROOT / "specs" / "lib" / "crafting.compo"
LETTERS = {"R": "rock", "h": "hammer", "T": "tree", "b": "bread", "w": "wheat", "s": "sticks", "a": "axe",
           "H": "house"}


def picture(model: GridModel, rows: list[str], agent: tuple[int, int], held: str | None = None) -> GridState:
    """One state from a drawing: `.` empty, letters as in LETTERS; missing cells are empty."""
    s = GridState.empty(model, 1)
    for r, line in enumerate(rows):
        for c, ch in enumerate(line):
            if ch != ".":
                s.cells[0, r, c] = model.kind(LETTERS[ch])
    s.agent[0] = agent
    s.held[0] = model.kind(held) if held else 0
    s.counts[:] = recount(model, s.cells, s.held)
    return s


def crafting_text() -> str:
    return LIBRARY.read_text()


def load_text(tmp_path: Path, text: str, name: str = "world.compo") -> ir.Spec:
    path = tmp_path / name
    path.write_text(text)
    return compodsl.load(path)


def kinds_at(model: GridModel, s: GridState) -> dict[tuple[int, int], str]:
    return {(int(r), int(c)): model.kinds[int(s.cells[0, r, c]) - 1] for r, c in zip(*np.nonzero(s.cells[0]), strict=True)}


def edit(text: str, old: str, new: str) -> str:
    """`text` with `old` replaced; fails loudly if the library no longer has `old`."""
    assert old in text, f"the crafting library no longer contains {old!r}"
    return text.replace(old, new)


def add_rule(text: str, name: str, declaration: str) -> str:
    """The library with one more rule declared and listed in the grid world."""
    text = edit(text, "    agent_eats_bread,\n  ],", f"    agent_eats_bread,\n    {name},\n  ],")
    return edit(text, "\nscene crafting", f"\n{declaration}\nscene crafting")
