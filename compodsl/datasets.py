"""Paired crafting demonstrations (thesis §6.5, "Data generation"), cached on disk.

Takes a compiled crafting world, a task family and a size; returns a
`PairedDataset`: N pairs of a reference and a demonstration of the same task,
each in its own random world, both by the noisy expert and both successful
(unsuccessful rollouts are discarded and counted). States are stored, not
images (a state is ~100 bytes, its image 3 kB); `compodsl_grid.render` draws
any batch of them when training needs pixels.

`load_or_build` keys the cache by the world's sha256 (`world_sha256`), the family, size, seed
and expert settings; each entry is a folder with `data.npz` (plain arrays,
loaded without pickle) and `manifest.json`:
`{"world_sha256", "family", "seed", "pairs", "attempts", "discarded", ...}`
(`world_sha256`: the world, skills and family the data depend on, so the
variants under specs/cpv/ share one dataset).
Both trajectories of a pair are stored whole, so training can use a pair
either way round.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from compodsl_grid.state import GridState, reset_state
from compodsl_grid.world import GridModel, describe
from numpy.typing import NDArray
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from compodsl import ir
from compodsl.planner import Demo, demonstrate, min_counts
from compodsl.sequences import TaskFamily, count_changes

FORMAT = 3  # bump when the stored arrays change meaning
MAX_WORLD_TRIES = 8  # fresh worlds tried per side of a pair before the task is dropped
_STATE_FIELDS = ("cells", "agent", "held", "hunger", "counts")


def spec_sha256(spec: ir.Spec) -> str:
    """Hash of the canonical IR with its imports (as `Program.spec_sha256`)."""
    def dump(s: ir.Spec) -> Any:
        return {"spec": s.model_dump(mode="json"), "library": {k: dump(v) for k, v in sorted(s.library.items())}}
    return hashlib.sha256(json.dumps(dump(spec), sort_keys=True).encode()).hexdigest()


@dataclass
class PairedDataset:
    """N (reference, demonstration) pairs; demo i's states are
    `states[offsets[i]:offsets[i+1]]`, its actions the same slice of `actions`
    minus one at the end (`actions` holds -1 on each demo's last state). The
    references are stored whole the same way (`ref_states`, `ref_actions`,
    `ref_offsets`): a pair can be used either way round, as the authors'
    loader does (cdevin/cpv `composite_dataset.py`, `ref_is_exp`)."""

    manifest: dict[str, Any]
    states: GridState  # [sum of demo lengths + 1 each]
    actions: NDArray[np.int8]  # aligned with `states`; -1 on a demo's final state
    offsets: NDArray[np.int64]  # [N + 1]
    ref_states: GridState
    ref_actions: NDArray[np.int8]
    ref_offsets: NDArray[np.int64]
    tasks: NDArray[np.int8]  # [N, longest task], skill numbers (manifest["skills"]), -1 padded
    changes: NDArray[np.int16]  # [N, K + 1], the reference's count changes

    def __len__(self) -> int:
        return int(self.offsets.shape[0] - 1)

    @property
    def ref_first(self) -> GridState:
        return self.ref_states.take(self.ref_offsets[:-1])

    @property
    def ref_last(self) -> GridState:
        return self.ref_states.take(self.ref_offsets[1:] - 1)

    def demo(self, i: int) -> tuple[GridState, NDArray[np.int8]]:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return self.states.take(slice(a, b)), self.actions[a:b - 1]

    def reference(self, i: int) -> tuple[GridState, NDArray[np.int8]]:
        a, b = int(self.ref_offsets[i]), int(self.ref_offsets[i + 1])
        return self.ref_states.take(slice(a, b)), self.ref_actions[a:b - 1]

    def task(self, i: int) -> tuple[str, ...]:
        names = self.manifest["skills"]
        return tuple(names[k] for k in self.tasks[i] if k >= 0)

    def split(self, validation: float = 0.1) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Pair indices for training and validation (90/10 in the thesis), fixed by the seed."""
        order = np.random.default_rng(self.manifest["seed"]).permutation(len(self))
        n_val = int(round(validation * len(self)))
        return np.sort(order[n_val:]), np.sort(order[:n_val])

    # ---- storage ------------------------------------------------------------------
    def save(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, NDArray[Any]] = {"actions": self.actions, "offsets": self.offsets, "tasks": self.tasks,
                                           "changes": self.changes, "ref_actions": self.ref_actions,
                                           "ref_offsets": self.ref_offsets}
        for prefix, st in (("ref_states", self.ref_states), ("states", self.states)):
            for f in _STATE_FIELDS:
                arrays[f"{prefix}.{f}"] = getattr(st, f)
        tmp = folder / "data.tmp.npz"
        np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
        tmp.replace(folder / "data.npz")
        (folder / "manifest.json").write_text(json.dumps(self.manifest, indent=2, sort_keys=True) + "\n")

    @classmethod
    def load(cls, folder: Path) -> PairedDataset:
        manifest = json.loads((folder / "manifest.json").read_text())
        with np.load(folder / "data.npz", allow_pickle=False) as z:
            def state(prefix: str) -> GridState:
                return GridState(*(z[f"{prefix}.{f}"] for f in _STATE_FIELDS))
            return cls(manifest, state("states"), z["actions"], z["offsets"], state("ref_states"), z["ref_actions"],
                       z["ref_offsets"], z["tasks"], z["changes"])


def _successful_demo(model: GridModel, task: tuple[Any, ...], rng: np.random.Generator, noise: float,
                     steps_per_skill: int) -> tuple[Demo | None, int]:
    """A successful demo of `task` in a fresh world, trying up to MAX_WORLD_TRIES worlds."""
    need = min_counts(model, task)
    for tries in range(1, MAX_WORLD_TRIES + 1):
        start = reset_state(model, [rng], need)
        d = demonstrate(model, task, start, rng, noise, steps_per_skill)
        if d.success:
            return d, tries
    return None, MAX_WORLD_TRIES


def build_paired(model: GridModel, family: TaskFamily, pairs: int, seed: int, noise: float = 0.1,
                 steps_per_skill: int = 80, progress: bool = True, spec_hash: str = "") -> PairedDataset:
    """Generate `pairs` reference/demo pairs of tasks drawn from `family`."""
    rng = np.random.Generator(np.random.PCG64(seed))
    skills = sorted({s.name for s in family.pool})
    longest = family.length[1] if family.sample else len(family.pool)
    refs_states, ref_actions, demos_states, demo_actions = [], [], [], []
    tasks = np.full((pairs, longest), -1, np.int8)
    changes = np.zeros((pairs, model.n_kinds + 1), np.int16)
    attempts = discarded = tasks_dropped = 0
    lengths: Counter[int] = Counter()
    t0 = time.perf_counter()
    with _bar(progress, f"demos of `{family.name}`", pairs) as bar:
        job = bar.add_task("pairs", total=pairs)
        i = 0
        while i < pairs:
            task = family.draw(rng)
            ref, n_ref = _successful_demo(model, task, rng, noise, steps_per_skill)
            demo, n_demo = (None, 0) if ref is None else _successful_demo(model, task, rng, noise, steps_per_skill)
            attempts += n_ref + n_demo
            discarded += n_ref + n_demo - (ref is not None) - (demo is not None)
            if ref is None or demo is None:
                tasks_dropped += 1
                continue
            refs_states.append(ref.states)
            ref_actions.append(np.concatenate([ref.actions, np.array([-1], np.int8)]))
            demos_states.append(demo.states)
            demo_actions.append(np.concatenate([demo.actions, np.array([-1], np.int8)]))
            tasks[i, : len(task)] = [skills.index(s.name) for s in task]
            ch = count_changes(ref.states.counts[0], ref.states.counts[-1], model.kinds)
            for name, d in ch.items():
                changes[i, model.kind(name)] = d
            lengths[len(task)] += 1
            i += 1
            bar.advance(job)
    offsets = np.concatenate([[0], np.cumsum([len(s) for s in demos_states])]).astype(np.int64)
    ref_offsets = np.concatenate([[0], np.cumsum([len(s) for s in refs_states])]).astype(np.int64)
    manifest = {
        "format": FORMAT, "world_sha256": spec_hash, "family": family.name, "seed": seed, "pairs": pairs,
        "noise": noise, "steps_per_skill": steps_per_skill, "skills": skills, "kinds": list(model.kinds),
        "attempts": attempts, "discarded": discarded, "tasks_dropped": tasks_dropped,
        "task_lengths": {str(k): v for k, v in sorted(lengths.items())},
        "demo_steps": int(offsets[-1] - pairs), "reference_steps": int(ref_offsets[-1] - pairs), "seconds": round(time.perf_counter() - t0, 2),
        "world": describe(model),
    }
    return PairedDataset(manifest, GridState.concat(demos_states), np.concatenate(demo_actions), offsets,
                         GridState.concat(refs_states), np.concatenate(ref_actions), ref_offsets, tasks, changes)


def cache_key(spec_hash: str, family: str, pairs: int, seed: int, noise: float, steps_per_skill: int) -> str:
    blob = json.dumps([FORMAT, spec_hash, family, pairs, seed, noise, steps_per_skill])
    return f"{family}-{pairs}-s{seed}-{hashlib.sha256(blob.encode()).hexdigest()[:12]}"


def world_sha256(spec: ir.Spec, family: TaskFamily) -> str:
    """Hash of what the demonstrations depend on: the file that declares the
    crafting scene (world, objects, rules, skills; with its imports) and the
    family's skills and lengths. Variants that differ only in their networks
    and losses (specs/cpv/*) share one dataset."""
    from compodsl_grid.world import find_scene

    _, owner = find_scene(spec)
    fam = [family.name, [(sk.name, [(t.object, t.change) for t in sk.tests]) for sk in family.pool],
           family.sample, list(family.length), family.replacement]
    return hashlib.sha256(json.dumps([spec_sha256(owner), fam]).encode()).hexdigest()


def load_or_build(spec: ir.Spec, model: GridModel, family: TaskFamily, pairs: int, seed: int, root: Path,
                  noise: float = 0.1, steps_per_skill: int = 80, progress: bool = True) -> PairedDataset:
    """The cached dataset for these settings, built (and saved) on a miss."""
    h = world_sha256(spec, family)
    folder = root / cache_key(h, family.name, pairs, seed, noise, steps_per_skill)
    if (folder / "manifest.json").is_file() and (folder / "data.npz").is_file():
        return PairedDataset.load(folder)
    data = build_paired(model, family, pairs, seed, noise, steps_per_skill, progress, spec_hash=h)
    data.save(folder)
    return data


class _NoBar:
    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def add_task(self, name: str, total: int) -> int:
        return 0

    def advance(self, job: int) -> None:
        return None


def _bar(show: bool, title: str, total: int) -> Any:
    if not show:
        return _NoBar()
    return Progress(TextColumn(f"[bold]{title}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TimeRemainingColumn(), transient=False)
