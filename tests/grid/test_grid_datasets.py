"""Paired demonstrations: pairing, success filtering, the manifest, the on-disk cache."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from compodsl_grid import GridModel

import compodsl.datasets as datasets
from compodsl import ir
from compodsl.planner import expected_changes
from compodsl.sequences import TaskProgram, count_changes


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory, spec: ir.Spec, model: GridModel,
          program: TaskProgram) -> tuple[datasets.PairedDataset, Path]:
    root = tmp_path_factory.mktemp("cache")
    data = datasets.load_or_build(spec, model, program.families["training"], pairs=30, seed=4, root=root,
                                  progress=False)
    return data, root


def test_pairs_show_one_task_in_two_different_worlds(built: tuple[datasets.PairedDataset, Path],
                                                     model: GridModel, program: TaskProgram) -> None:
    data, _ = built
    assert len(data) == 30
    for i in range(len(data)):
        states, actions = data.demo(i)
        task = tuple(program.skills[n] for n in data.task(i))
        assert 1 <= len(task) <= 4
        assert len(actions) == len(states) - 1 and (actions >= 0).all()
        want = expected_changes(model, task)
        assert count_changes(states.counts[0], states.counts[-1], model.kinds) == want  # the demo did the task
        ref = {model.kinds[k - 1]: int(v) for k, v in enumerate(data.changes[i]) if v and k}
        assert ref == want  # ... and so did its reference
        # different random worlds
        assert not (states.cells[0] == data.ref_first.cells[i]).all()
        ref_states, ref_actions = data.reference(i)
        assert (ref_states.cells[0] == data.ref_first.cells[i]).all() and (ref_actions >= 0).all()
        assert count_changes(ref_states.counts[0], ref_states.counts[-1], model.kinds) == want


def test_the_manifest_records_the_spec_seed_and_counts(built: tuple[datasets.PairedDataset, Path],
                                                       spec: ir.Spec, program: TaskProgram) -> None:
    data, root = built
    (folder,) = list(root.iterdir())
    m = json.loads((folder / "manifest.json").read_text())
    assert m["world_sha256"] == datasets.world_sha256(spec, program.families["training"])
    assert len(m["world_sha256"]) == 64
    assert m["seed"] == 4 and m["pairs"] == 30 and m["family"] == "training" and m["noise"] == 0.1
    assert m["attempts"] == 60 + m["discarded"]  # every attempt either kept or discarded
    assert sum(m["task_lengths"].values()) == 30
    assert m["demo_steps"] == int((data.actions >= 0).sum())


def test_a_second_call_loads_the_cache_instead_of_rebuilding(built: tuple[datasets.PairedDataset, Path],
                                                              spec: ir.Spec, model: GridModel,
                                                              program: TaskProgram,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    data, root = built

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("rebuilt a cached dataset")

    monkeypatch.setattr(datasets, "build_paired", refuse)
    again = datasets.load_or_build(spec, model, program.families["training"], pairs=30, seed=4, root=root,
                                   progress=False)
    assert again.manifest == data.manifest
    assert (again.states.cells == data.states.cells).all() and (again.actions == data.actions).all()
    assert (again.offsets == data.offsets).all() and (again.changes == data.changes).all()
    assert (again.ref_states.cells == data.ref_states.cells).all() and (again.ref_offsets == data.ref_offsets).all()


def test_other_settings_are_other_cache_entries_and_seeds_reproduce(spec: ir.Spec, model: GridModel,
                                                                    program: TaskProgram, tmp_path: Path) -> None:
    fam = program.families["two"]
    a = datasets.load_or_build(spec, model, fam, pairs=5, seed=1, root=tmp_path, progress=False)
    b = datasets.build_paired(model, fam, pairs=5, seed=1, progress=False)
    c = datasets.load_or_build(spec, model, fam, pairs=5, seed=2, root=tmp_path, progress=False)
    assert len(list(tmp_path.iterdir())) == 2
    assert (a.states.cells == b.states.cells).all() and (a.actions == b.actions).all()
    assert a.states.cells.shape != c.states.cells.shape or not (a.states.cells == c.states.cells).all()


def test_the_split_is_ninety_ten_and_disjoint(built: tuple[datasets.PairedDataset, Path]) -> None:
    data, _ = built
    train, val = data.split(0.1)
    assert len(val) == 3 and len(train) == 27
    assert not set(train.tolist()) & set(val.tolist())


def test_stored_arrays_load_without_pickle(built: tuple[datasets.PairedDataset, Path]) -> None:
    _, root = built
    (folder,) = list(root.iterdir())
    with np.load(folder / "data.npz", allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
