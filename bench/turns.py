"""Two configurations of a process-wide setting, each in fresh processes, taking turns.

`bench/allocator.py` (the heap) and `bench/collect_render.py` (the renderers) compare
settings that a process cannot undo once made, so every measurement is a child process
of the bench (`python BENCH ... --child ARGS 0|1`), baseline and candidate alternating
which goes first in a round so that both see the same machine load. Each child prints
its measurement as the last line of its output, one JSON object.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

Row = dict[str, Any]


def child_env(*paths: Path, **extra: str) -> dict[str, str]:
    """This environment with `paths` first on PYTHONPATH (the tree under test) and `extra` set."""
    return {**os.environ, **extra, "PYTHONPATH": os.pathsep.join([*map(str, paths), os.environ.get("PYTHONPATH", "")])}


def in_turns(command: list[str], rounds: int, env: dict[str, str], label: str,
             show: Callable[[Row], str]) -> tuple[list[Row], list[Row]]:
    """(baseline rows, candidate rows), `rounds` of each: a child runs `command` with "0"
    (baseline) or "1" (candidate) appended; `label`, the configuration and `show(row)`
    are printed to stderr as each ends."""
    runs: dict[bool, list[Row]] = {False: [], True: []}
    for i in range(rounds):
        for candidate in ((False, True) if i % 2 == 0 else (True, False)):  # each leads in turn
            out = subprocess.run([*command, "1" if candidate else "0"], capture_output=True, text=True, env=env,
                                 check=True)
            row = json.loads(out.stdout.strip().splitlines()[-1])
            runs[candidate].append(row)
            print(f"{label} {'candidate' if candidate else 'baseline'}: {show(row)}", file=sys.stderr, flush=True)
    return runs[False], runs[True]


def paired(base: list[Row], cand: list[Row], key: str) -> float:
    """Median over rounds of the baseline's `key` over the candidate's in the same round
    (> 1: the candidate is faster); a drift of the host's speed cancels out of each ratio."""
    return round(statistics.median(b[key] / c[key] for b, c in zip(base, cand, strict=True)), 3)
