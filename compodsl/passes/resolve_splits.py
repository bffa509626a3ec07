"""Pass 2, split resolution: which worlds train and which are held out.

Takes the `WorldTable`, returns a `SplitPlan`. Holdout and train patterns are
checked against the DoV values (a misspelt value is a diagnostic with a
suggestion). Patterns are boxes in the world grid (a value or `*` per DoV), so
counts and per-value questions ("does any training world use robot=arm4?") are
answered by counting a union of boxes, never by walking the worlds: the cost
follows the number of patterns and DoV values, not the product.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property

from compodsl import ir
from compodsl.errors import CompileError, CompoError, DiagnosticSink, did_you_mean
from compodsl.passes.state import Compilation
from compodsl.worlds import Split, World, WorldSpace

Box = tuple[int | None, ...]  # a value index per DoV, None for `*`


def count_union(boxes: Sequence[Box], sizes: Sequence[int], d: int = 0) -> int:
    """How many grid points the union of `boxes` covers (recursive split per DoV)."""
    if not boxes:
        return 0
    if d == len(sizes):
        return 1
    mentioned = {b[d] for b in boxes if b[d] is not None}
    total = 0
    for x in mentioned:
        total += count_union([b for b in boxes if b[d] is None or b[d] == x], sizes, d + 1)
    rest = sizes[d] - len(mentioned)
    if rest:
        total += rest * count_union([b for b in boxes if b[d] is None], sizes, d + 1)
    return total


@dataclass(frozen=True)
class SplitRule:
    dov: int
    value: int
    keep: int
    span: object


@dataclass(frozen=True)
class SplitPlan:
    dovs: tuple[str, ...]
    values: tuple[tuple[str, ...], ...]
    holdout: tuple[tuple[Box, ir.WorldPattern], ...]
    train: tuple[tuple[Box, ir.WorldPattern], ...]
    rule: SplitRule | None

    @cached_property
    def sizes(self) -> tuple[int, ...]:
        return tuple(len(v) for v in self.values)

    @cached_property
    def _index(self) -> list[dict[str, int]]:
        return [{v: i for i, v in enumerate(vals)} for vals in self.values]

    def point(self, world: World) -> tuple[int, ...]:
        return tuple(idx[v] for idx, v in zip(self._index, world.values, strict=False))

    def world(self, point: Sequence[int]) -> World:
        return World(self.dovs, tuple(vals[i] for vals, i in zip(self.values, point, strict=False)))

    # ---- membership ---------------------------------------------------------
    def _rank(self, point: Sequence[int], skip: int) -> int:
        r = 0
        for j, (i, n) in enumerate(zip(point, self.sizes, strict=False)):
            if j != skip:
                r = r * n + i
        return r

    def split(self, world: World) -> Split:
        """Same answer as `WorldSpace.split`, in time independent of the universe size."""
        p = self.point(world)
        if self.train:
            return "train" if any(_inside(p, b) for b, _ in self.train) else "holdout"
        if any(_inside(p, b) for b, _ in self.holdout):
            return "holdout"
        r = self.rule
        if r is not None and p[r.dov] == r.value:
            return "train" if self._rank(p, r.dov) < r.keep else "holdout"
        return "train"

    def _kept(self) -> Iterator[tuple[int, ...]]:
        """Worlds the split rule keeps for training (the first `keep` with its value)."""
        r = self.rule
        if r is None:
            return
        others = [n for j, n in enumerate(self.sizes) if j != r.dov]
        total = 1
        for n in others:
            total *= n
        for rank in range(min(r.keep, total)):
            digits = []
            for n in reversed(others):
                rank, x = divmod(rank, n)
                digits.append(x)
            digits.reverse()
            digits.insert(r.dov, r.value)
            yield tuple(digits)

    def _held_boxes(self) -> list[Box]:
        boxes = [b for b, _ in self.holdout]
        if self.rule is not None:
            boxes.append(tuple(self.rule.value if j == self.rule.dov else None for j in range(len(self.sizes))))
        return boxes

    def count(self, split: Split, fix: tuple[int, int] | None = None) -> int:
        """Number of worlds in `split`, optionally only those with DoV `fix[0]` = value `fix[1]`."""
        sizes = list(self.sizes)
        if fix is not None:
            sizes[fix[0]] = 1

        def restrict(boxes: list[Box]) -> list[Box]:
            if fix is None:
                return boxes
            d, v = fix
            return [tuple(0 if j == d else x for j, x in enumerate(b)) for b in boxes if b[d] in (None, v)]

        total = 1
        for n in sizes:
            total *= n
        if self.train:
            n_train = count_union(restrict([b for b, _ in self.train]), sizes)
        else:
            held = count_union(restrict(self._held_boxes()), sizes)
            pattern_boxes = [b for b, _ in self.holdout]
            kept = sum(1 for k in self._kept()
                       if (fix is None or k[fix[0]] == fix[1]) and not any(_inside(k, b) for b in pattern_boxes))
            n_train = total - held + kept
        return n_train if split == "train" else total - n_train

    @cached_property
    def _mentioned(self) -> list[set[int]]:
        """Per DoV, the values some pattern, the rule or a kept world names; all other
        values of that DoV are alike, so their per-value answers are computed once."""
        out: list[set[int]] = [set() for _ in self.sizes]
        for b, _ in self.holdout + self.train:
            for d, x in enumerate(b):
                if x is not None:
                    out[d].add(x)
        if self.rule is not None:
            out[self.rule.dov].add(self.rule.value)
            for k in self._kept():
                for d, x in enumerate(k):
                    out[d].add(x)
        return out

    def count_with(self, split: Split, dov: int, value: int) -> int:
        """`count(split, (dov, value))`, memoised over values no pattern tells apart."""
        key = (split, dov, value if value in self._mentioned[dov] else -1)
        memo = self.__dict__.setdefault("_memo", {})
        if key not in memo:
            memo[key] = self.count(split, (dov, value))
        return memo[key]  # type: ignore[no-any-return]

    def trains(self, dov: int, value: int) -> bool:
        """Does some training world have DoV `dov` = `value`?"""
        return self.count_with("train", dov, value) > 0

    def covering_pattern(self, dov: int, value: int) -> ir.WorldPattern | None:
        """The first holdout pattern that holds out worlds with this value (for hints)."""
        for b, p in self.holdout:
            if b[dov] in (None, value):
                return p
        return None


def _inside(p: Sequence[int], b: Box) -> bool:
    return all(x is None or x == i for x, i in zip(b, p, strict=False))


def _boxes(patterns: tuple[ir.WorldPattern, ...], dovs: tuple[str, ...], values: tuple[tuple[str, ...], ...],
           sink: DiagnosticSink) -> tuple[tuple[Box, ir.WorldPattern], ...]:
    out = []
    for p in patterns:
        if len(p.parts) != len(dovs):
            continue  # reported by resolve (E110)
        box: list[int | None] = []
        ok = True
        for dov, vals, part in zip(dovs, values, p.parts, strict=False):
            if part == "*":
                box.append(None)
            elif part in vals:
                box.append(vals.index(part))
            else:
                ok = False
                sink.error("E113", f"world pattern `{p.text}`: dov `{dov}` has no value `{part}`", p.span,
                           did_you_mean(part, vals) or "its values: " + ", ".join(vals[:12]))
        if ok:
            out.append((tuple(box), p))
    return tuple(out)


def _listed_worlds(spec: ir.Spec, space: WorldSpace, sink: DiagnosticSink) -> None:
    """World names listed by train and evaluate blocks of this universe (`worlds = ["arm3/red"]`;
    a block without `universe` runs on the file's first) parse in its world space
    (`WorldSpace.world`): E110 / E113 at the name, here rather than when the run is planned."""
    u = space.universe
    first = next(iter(spec.of_kind(ir.Universe)), None)
    for b in (*spec.of_kind(ir.Train), *spec.of_kind(ir.Evaluate)):
        named = next((x.value for x in ir.run_settings(b) if x.name == "universe"), None)
        if (named.target if isinstance(named, ir.Ref) else first.name if first else None) != u.name:
            continue
        for item in ir.listed_strings(b, "worlds"):
            try:
                space.world(item.value, item.span)
            except CompoError as e:
                sink.items.extend(e.diagnostics)


def resolve_splits(c: Compilation) -> Compilation:
    w = c.need_worlds()
    u = w.universe
    dovs = w.space.dovs
    values = w.space.values
    sink = DiagnosticSink()
    holdout = _boxes(u.holdout, dovs, values, sink)
    train = _boxes(u.train, dovs, values, sink)
    rule = None
    if w.space.rule is not None:
        r = w.space.rule
        span = next((s.span for s in u.settings if s.name == "split"), u.span)
        if r.dov not in dovs:
            sink.error("E113", f"split rule names dov `{r.dov}`, which universe `{u.name}` does not vary", span,
                       did_you_mean(r.dov, dovs) or "its dovs: " + ", ".join(dovs))
        elif r.value not in values[dovs.index(r.dov)]:
            vals = values[dovs.index(r.dov)]
            sink.error("E113", f"split rule: dov `{r.dov}` has no value `{r.value}`", span,
                       did_you_mean(r.value, vals) or "its values: " + ", ".join(vals[:12]))
        else:
            i = dovs.index(r.dov)
            rule = SplitRule(i, values[i].index(r.value), r.keep, span)
    _listed_worlds(c.spec, w.space, sink)
    sink.raise_if_any(CompileError)
    plan = SplitPlan(dovs, values, holdout, train, rule)
    if plan.count("train") == 0:
        sink.error("E305", f"universe `{u.name}` has no training world: every world is held out", u.span,
                   "hold out fewer worlds")
        sink.raise_if_any(CompileError)
    return c.with_(splits=plan)


def dump(c: Compilation) -> str:
    s = c.need_splits()
    lines = [f"train: {s.count('train')} world(s), holdout: {s.count('holdout')} world(s)"]
    lines += [f"  holdout {p.text}" for _, p in s.holdout]
    lines += [f"  train {p.text}" for _, p in s.train]
    if s.rule is not None:
        lines.append(f"  rule: hold out {s.dovs[s.rule.dov]}={s.values[s.rule.dov][s.rule.value]} "
                     f"except the first {s.rule.keep}")
    return "\n".join(lines)
