"""Skills' success predicates, task families, evaluation settings, and their diagnostics."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from compodsl_grid import GridModel
from grid_helpers import crafting_text, edit, load_text

import compodsl
from compodsl.sequences import (
    CompositionSetting,
    CountTest,
    SequenceError,
    SequenceSetting,
    Skill,
    TaskProgram,
    add_changes,
    count_changes,
    progress,
)

KINDS = ("tree", "house")


def counts(tree: int, house: int) -> np.ndarray:
    return np.array([0, tree, house])


@pytest.mark.parametrize("change,before,after,holds", [
    ("decreases", 3, 2, True), ("decreases", 3, 3, False), ("decreases", 3, 4, False),
    ("increases", 3, 4, True), ("increases", 3, 3, False), ("unchanged", 3, 3, True), ("unchanged", 3, 1, False),
])
def test_count_tests(change: str, before: int, after: int, holds: bool) -> None:
    t = CountTest("tree", change)  # type: ignore[arg-type]
    assert bool(t.holds(counts(before, 0), counts(after, 0), KINDS)) is holds


def test_a_skill_holds_when_all_its_tests_hold_and_batches_evaluate_per_env() -> None:
    sk = Skill("x", (CountTest("tree", "decreases"), CountTest("house", "increases")))
    start = np.stack([counts(2, 0)] * 3)
    now = np.stack([counts(1, 1), counts(1, 0), counts(2, 1)])
    assert sk.holds(start, now, KINDS).tolist() == [True, False, False]


def test_skills_complete_in_order_each_against_the_counts_when_the_previous_one_ended() -> None:
    chop = Skill("chop", (CountTest("tree", "decreases"),))
    build = Skill("build", (CountTest("house", "increases"),))
    task = (build, chop)
    done, start = progress(task, KINDS, 0, counts(3, 0), counts(2, 0))
    assert done == 0  # chopping first does not count: build comes first
    done, start = progress(task, KINDS, 0, counts(3, 0), counts(2, 1))
    assert done == 1 and (start == counts(2, 1)).all()
    done, _ = progress(task, KINDS, done, start, counts(2, 1))
    assert done == 1  # the earlier chop was before build ended: it does not count
    done, _ = progress(task, KINDS, done, start, counts(1, 1))
    assert done == 2


def test_count_changes_are_a_multiset_and_add_up() -> None:
    a = count_changes(counts(3, 0), counts(2, 1), KINDS)
    assert a == {"tree": -1, "house": 1}
    assert add_changes(a, {"tree": -1}, {"house": -1}) == {"tree": -2}


def test_the_shipped_skills_and_families(program: TaskProgram) -> None:
    assert set(program.skills) == {"chop_tree", "break_rock", "build_house", "make_bread", "eat_bread"}
    assert program.skills["build_house"].tests == (CountTest("house", "increases"),)
    fam = program.families["training"]
    assert fam.sample and fam.length == (1, 4) and fam.replacement
    # §6.4.1: 1-4 skills with replacement from five: 5 + 25 + 125 + 625 ordered tasks
    assert fam.count() == 780
    rng = np.random.default_rng(0)
    lengths = Counter(len(fam.draw(rng)) for _ in range(2000))
    assert set(lengths) == {1, 2, 3, 4} and min(lengths.values()) > 400
    assert {len(program.families[n].draw(rng)) for n in ("four", "eight", "sixteen")} == {4, 8, 16}


def test_sampling_without_replacement_never_repeats_a_skill(tmp_path: Path) -> None:
    text = crafting_text() + ("\ntasks distinct = sample [chop_tree, break_rock, build_house, make_bread, eat_bread]"
                              " length 3..5 without replacement\n")
    fam = TaskProgram.from_spec(load_text(tmp_path, text)).families["distinct"]
    rng = np.random.default_rng(1)
    for _ in range(200):
        t = fam.draw(rng)
        assert 3 <= len(t) <= 5 and len({s.name for s in t}) == len(t)
    assert fam.count() == 5 * 4 * 3 + 5 * 4 * 3 * 2 + 120


def test_drawing_more_skills_than_the_pool_without_replacement_is_an_error(tmp_path: Path) -> None:
    text = crafting_text() + "\ntasks too_long = sample [chop_tree, eat_bread] length 1..3 without replacement\n"
    with pytest.raises(SequenceError, match="draws up to 3 skills without replacement from a pool of 2"):
        TaskProgram.from_spec(load_text(tmp_path, text))


def test_a_count_test_needs_a_change(tmp_path: Path) -> None:
    text = edit(crafting_text(), "skill eat_bread { success count(bread) decreases }",
                "skill eat_bread { success count(bread) }")
    with pytest.raises(SequenceError) as e:
        TaskProgram.from_spec(load_text(tmp_path, text))
    assert e.value.diagnostics[0].code == "E625" and "decreases" in (e.value.diagnostics[0].hint or "")


def test_the_table_6_1_settings_come_from_the_spec() -> None:
    from grid_helpers import ROOT

    program = TaskProgram.from_spec(compodsl.load(ROOT / "specs" / "cpv" / "crafting.compo"))
    by_name = {s.name: s for s in program.settings}
    seqs = {n: (s.family.length, s.horizon) for n, s in by_name.items() if isinstance(s, SequenceSetting)}
    assert seqs == {"four_skills": ((4, 4), 160), "eight_skills": ((8, 8), 280), "sixteen_skills": ((16, 16), 550)}
    comps = {n: (tuple(f.length for f in s.parts), s.combine) for n, s in by_name.items()
             if isinstance(s, CompositionSetting)}
    assert comps == {"one_plus_one": (((1, 1), (1, 1)), "sum"), "two_two": (((2, 2), (2, 2)), "sum"),
                     "four_four": (((4, 4), (4, 4)), "sum")}
    assert program.expert is not None and program.expert.family.name == "training" and program.expert.noise == 0.1


def test_the_naive_variant_composes_by_averaging_frames() -> None:
    from grid_helpers import ROOT

    program = TaskProgram.from_spec(compodsl.load(ROOT / "specs" / "cpv" / "crafting_naive.compo"))
    assert {s.combine for s in program.settings if isinstance(s, CompositionSetting)} == {"mean"}


def test_a_success_test_on_an_unknown_kind_says_so(model: GridModel) -> None:
    with pytest.raises(SequenceError, match="counts `iron`"):
        CountTest("iron", "decreases").holds(np.zeros(9), np.zeros(9), model.kinds)
