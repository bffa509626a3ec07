"""Task sequences (thesis §6.4): skills, task families and evaluation settings.

Takes a loaded `ir.Spec` and returns a `TaskProgram`:

- `Skill`s with declarative success tests on object counts
  (`skill chop_tree { success count(tree) decreases }`), evaluated on the
  counts at the skill's start and now;
- `TaskFamily`s: a fixed list of skills, or lists sampled from a pool with a
  length range, with or without replacement;
- evaluation settings from `evaluate` cases: "n skills"
  (`case four = sequence(four, horizon = 160)`) and "a + b"
  (`case one_plus_one = compose([one, one], horizon = 100)`);
- the expert and the family it demonstrates (a train block's
  `expert = grid_planner(noise = 0.1)` and `tasks = training`).

Nothing here knows the simulator: counts are arrays indexed by the kind
numbers of a world (`kinds[k - 1]` names kind k, index 0 is unused).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from compodsl import ir
from compodsl.errors import CompoError, Diagnostic, did_you_mean
from compodsl.evaluate import owner_of, params
from compodsl.spans import Span
from compodsl.vocabulary.grid import ComposeCase, GridPlanner, SequenceCase
from compodsl.vocabulary.types import DeclRef

Change = Literal["increases", "decreases", "unchanged"]
Counts = npt.NDArray[np.integer]


class SequenceError(CompoError):
    stage = "task sequences"


@dataclass(frozen=True)
class CountTest:
    """`count(object) increases|decreases|unchanged`."""

    object: str
    change: Change

    def holds(self, start: Counts, now: Counts, kinds: Sequence[str]) -> npt.NDArray[np.bool_]:
        """Per env (last axis = kinds): does the count of `object` change so?"""
        k = _index(kinds, self.object)
        d = now[..., k].astype(np.int64) - start[..., k].astype(np.int64)
        if self.change == "increases":
            return np.asarray(d > 0)
        if self.change == "decreases":
            return np.asarray(d < 0)
        return np.asarray(d == 0)


@dataclass(frozen=True)
class Skill:
    """A named sub-task, done when all its count tests hold."""

    name: str
    tests: tuple[CountTest, ...]
    span: Span | None = field(default=None, compare=False)

    def holds(self, start: Counts, now: Counts, kinds: Sequence[str]) -> npt.NDArray[np.bool_]:
        out = np.ones(np.shape(now)[:-1], bool)
        for t in self.tests:
            out &= t.holds(start, now, kinds)
        return out


Task = tuple[Skill, ...]


def progress(task: Sequence[Skill], kinds: Sequence[str], done: int, start: Counts, now: Counts
             ) -> tuple[int, Counts]:
    """Advance a task's skill pointer: skills complete in order; each next
    skill is tested against the counts when the previous one completed."""
    while done < len(task) and bool(task[done].holds(start, now, kinds)):
        done += 1
        start = now.copy()
    return done, start


def count_changes(start: Counts, end: Counts, kinds: Sequence[str]) -> dict[str, int]:
    """The multiset of count changes between two states: kind -> net change (non-zero only)."""
    d = end.astype(np.int64) - start.astype(np.int64)
    return {n: int(d[k]) for k, n in enumerate(kinds, 1) if d[k] != 0}


def add_changes(*changes: dict[str, int]) -> dict[str, int]:
    """The multiset sum (a composition must do every reference's changes)."""
    out: dict[str, int] = {}
    for c in changes:
        for k, v in c.items():
            out[k] = out.get(k, 0) + v
    return {k: v for k, v in out.items() if v != 0}


@dataclass(frozen=True)
class TaskFamily:
    """Skill lists: fixed (`items`), or sampled from the pool with a length
    in `length` (inclusive) with or without replacement."""

    name: str
    pool: tuple[Skill, ...]
    sample: bool
    length: tuple[int, int]
    replacement: bool
    span: Span | None = field(default=None, compare=False)

    def draw(self, rng: np.random.Generator) -> Task:
        if not self.sample:
            return self.pool
        n = int(rng.integers(self.length[0], self.length[1] + 1))
        idx = rng.choice(len(self.pool), size=n, replace=self.replacement)
        return tuple(self.pool[int(i)] for i in idx)

    def count(self) -> int:
        """How many distinct ordered tasks the family holds."""
        if not self.sample:
            return 1
        p = len(self.pool)
        total = 0
        for n in range(self.length[0], self.length[1] + 1):
            if self.replacement:
                total += p ** n
            else:
                perm = 1
                for i in range(n):
                    perm *= p - i
                total += perm
        return total


@dataclass(frozen=True)
class SequenceSetting:
    """Evaluation "n skills": one reference per episode, drawn from `family`."""

    name: str
    family: TaskFamily
    horizon: int
    episodes: int


@dataclass(frozen=True)
class CompositionSetting:
    """Evaluation "a + b": one reference from each family, summed."""

    name: str
    parts: tuple[TaskFamily, ...]
    horizon: int
    episodes: int
    combine: Literal["sum", "mean"] = "sum"


EvalSetting = SequenceSetting | CompositionSetting


@dataclass(frozen=True)
class ExpertSettings:
    family: TaskFamily
    noise: float
    steps_per_skill: int


@dataclass(frozen=True)
class TaskProgram:
    """Everything about task sequences that a spec declares."""

    skills: dict[str, Skill]
    families: dict[str, TaskFamily]
    settings: tuple[EvalSetting, ...]
    expert: ExpertSettings | None

    @classmethod
    def from_spec(cls, spec: ir.Spec) -> TaskProgram:
        return _Builder(spec).build()


def _index(kinds: Sequence[str], name: str) -> int:
    try:
        return list(kinds).index(name) + 1
    except ValueError:
        raise SequenceError(Diagnostic("E621", f"a success test counts `{name}`, which this world does not have",
                                       None, did_you_mean(name, kinds))) from None


# ---- from the IR ----------------------------------------------------------------
class _Builder:
    def __init__(self, spec: ir.Spec) -> None:
        self.spec = spec
        self.diags: list[Diagnostic] = []
        self.skills: dict[str, Skill] = {}
        self.families: dict[str, TaskFamily] = {}

    def build(self) -> TaskProgram:
        settings: list[EvalSetting] = []
        for ev in self.spec.of_kind(ir.Evaluate):
            for case in ev.cases:
                if isinstance(case.value, ir.Call) and case.value.fn in ("sequence", "compose"):
                    s = self.setting(case)
                    if s is not None:
                        settings.append(s)
        expert = None
        for tr in self.spec.of_kind(ir.Train):
            planner = next((s.value for s in tr.settings if s.name == "expert" and isinstance(s.value, ir.Call)
                            and s.value.fn == "grid_planner"), None)
            tasks = next((s.value for s in tr.settings if s.name == "tasks" and isinstance(s.value, ir.Ref)), None)
            if planner is None:
                continue
            p = params(planner, self.spec)
            assert isinstance(p, GridPlanner)
            if tasks is None:
                self.diags.append(Diagnostic("E626", "the crafting expert needs a task family to demonstrate",
                                             tr.span, "add `tasks = <family>` to the train block"))
                continue
            fam = self.family_ref(DeclRef(tasks.target, "tasks"), self.spec)
            if fam is not None:
                expert = ExpertSettings(fam, p.noise, p.steps_per_skill)
        for owner in [self.spec, *self.spec.library.values()]:
            for t in owner.of_kind(ir.Tasks):
                self.family(t, owner)
        if self.diags:
            raise SequenceError(self.diags)
        return TaskProgram(dict(self.skills), dict(self.families), tuple(settings), expert)

    def setting(self, case: ir.Case) -> EvalSetting | None:
        assert isinstance(case.value, ir.Call)
        p = params(case.value, self.spec)
        if isinstance(p, SequenceCase):
            fam = self.family_ref(p.tasks, self.spec)
            return SequenceSetting(case.name, fam, p.horizon, p.episodes) if fam else None
        assert isinstance(p, ComposeCase)
        parts = [self.family_ref(t, self.spec) for t in p.parts]
        if any(f is None for f in parts):
            return None
        return CompositionSetting(case.name, tuple(f for f in parts if f is not None), p.horizon, p.episodes, p.combine)

    def family_ref(self, ref: DeclRef, spec: ir.Spec) -> TaskFamily | None:
        d = spec.lookup(ref.target)
        if not isinstance(d, ir.Tasks):
            return None
        return self.family(d, owner_of(spec, ref.target))

    def family(self, t: ir.Tasks, owner: ir.Spec) -> TaskFamily | None:
        key = t.name if owner is self.spec else f"{_alias(self.spec, owner)}.{t.name}"
        if key in self.families:
            return self.families[key]
        pool: list[Skill] = []
        for item in t.items:
            sk = self.skill_ref(item, owner)
            if sk is None:
                self.diags.append(Diagnostic("E622", f"task family `{t.name}`: `{_text(item)}` is not a skill",
                                             item.span, "list skills, e.g. `[chop_tree, eat_bread]`"))
                return None
            pool.append(sk)
        if not pool:
            self.diags.append(Diagnostic("E622", f"task family `{t.name}` has no skills", t.span,
                                         "list at least one skill"))
            return None
        lo, hi = (int(t.length.lo), int(t.length.hi)) if t.length else (len(pool), len(pool))
        replacement = bool(t.replacement) if t.replacement is not None else True
        if t.sample and not replacement and hi > len(pool):
            self.diags.append(Diagnostic("E623", f"task family `{t.name}` draws up to {hi} skills without "
                                         f"replacement from a pool of {len(pool)}", t.length.span if t.length else
                                         t.span, f"lower the length to at most {len(pool)} or sample `with "
                                         "replacement`"))
            return None
        fam = TaskFamily(t.name, tuple(pool), t.sample, (lo, hi), replacement, t.span)
        self.families[key] = fam
        return fam

    def skill_ref(self, v: ir.Value, owner: ir.Spec) -> Skill | None:
        if not isinstance(v, ir.Ref) or v.attrs:
            return None
        d = owner.lookup(v.target)
        if not isinstance(d, ir.Skill):
            return None
        return self.skill(d)

    def skill(self, d: ir.Skill) -> Skill:
        if d.name in self.skills:
            return self.skills[d.name]
        tests: list[CountTest] = []
        for p in d.success:
            e = p.expr
            obj = e.args[0] if isinstance(e, ir.Call) and e.fn == "count" and e.args else None
            if not isinstance(obj, ir.Ref):
                self.diags.append(Diagnostic("E624", f"skill `{d.name}`: `{_text(e)}` is not a count test",
                                             p.span, "write `success count(object) increases|decreases|unchanged`"))
                continue
            if p.change is None:
                self.diags.append(Diagnostic("E625", f"skill `{d.name}`: `count({obj.text})` needs a change",
                                             p.span, f"say how it changes: `count({obj.text}) decreases`"))
                continue
            tests.append(CountTest(obj.target.rsplit(".", 1)[-1], p.change))
        sk = Skill(d.name, tuple(tests), d.span)
        self.skills[d.name] = sk
        return sk


def _alias(spec: ir.Spec, owner: ir.Spec) -> str:
    for a, lib in spec.library.items():
        if lib is owner:
            return a
    return owner.file


def _text(v: ir.Value) -> str:
    if isinstance(v, ir.Ref):
        return v.text
    if isinstance(v, ir.Call):
        return f"{v.fn}(...)"
    return v.kind
