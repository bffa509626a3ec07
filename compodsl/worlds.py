"""Worlds of a universe: lazy enumeration and train / holdout splits (§3.3).

A world fixes one value per DoV and is named by its values in DoV order
(`arm4/black`). A universe of 10^9 worlds is never materialised: `WorldSpace`
computes its size, indexes worlds by mixed-radix position, and tests split
membership per world. Split rules, in order of precedence:

- `train w, ...` lists the training worlds explicitly (all others are held out);
- `holdout w, ...` lists held-out worlds (patterns may use `*`);
- `split = hold_out_value(dov = d, value = v, keep = k)`: hold out every world
  with d = v except the first k of them (in enumeration order).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

from compodsl import ir
from compodsl.errors import CompoError, Diagnostic, did_you_mean
from compodsl.evaluate import nested_params, py_value, setting
from compodsl.spans import Span

Split = Literal["train", "holdout"]


@dataclass(frozen=True)
class World:
    """One world: a value name per DoV, in DoV order."""

    dovs: tuple[str, ...]
    values: tuple[str, ...]

    @property
    def name(self) -> str:
        return "/".join(self.values)

    def value(self, dov: str) -> str:
        return self.values[self.dovs.index(dov)]

    def as_dict(self) -> dict[str, str]:
        return dict(zip(self.dovs, self.values))


@dataclass(frozen=True)
class SplitRule:
    dov: str
    value: str
    keep: int


class WorldSpace:
    """The worlds of one universe, enumerated lazily."""

    def __init__(self, spec: ir.Spec, universe: ir.Universe) -> None:
        self.spec = spec
        self.universe = universe
        dovs = []
        for ref in universe.dovs:
            d = spec.lookup(ref.target)
            if not isinstance(d, ir.Dov):
                raise CompoError(Diagnostic("E106", f"`{ref.text}` is not a dov", ref.span))
            dovs.append(d)
        self.dov_decls: tuple[ir.Dov, ...] = tuple(dovs)
        self.dovs: tuple[str, ...] = tuple(d.name for d in dovs)
        self.values: tuple[tuple[str, ...], ...] = tuple(tuple(v.name for v in d.values) for d in dovs)
        self._index = [{v: i for i, v in enumerate(vals)} for vals in self.values]

    def __len__(self) -> int:
        n = 1
        for vals in self.values:
            n *= len(vals)
        return n

    def __iter__(self) -> Iterator[World]:
        for combo in itertools.product(*self.values):
            yield World(self.dovs, combo)

    def at(self, index: int) -> World:
        """The world at a position in enumeration order (last DoV fastest)."""
        parts = []
        for vals in reversed(self.values):
            index, r = divmod(index, len(vals))
            parts.append(vals[r])
        return World(self.dovs, tuple(reversed(parts)))

    def position(self, world: World) -> int:
        i = 0
        for idx, v in zip(self._index, world.values):
            i = i * len(idx) + idx[v]
        return i

    def world(self, name: str, span: Span | None = None) -> World:
        """Parse `arm4/black` into a World, with a diagnostic naming what is wrong (at
        `span`, where the name was written)."""
        parts = tuple(name.split("/"))
        if len(parts) != len(self.dovs):
            raise CompoError(Diagnostic("E110", f"world `{name}` names {len(parts)} value(s) but universe "
                                        f"`{self.universe.name}` has {len(self.dovs)} dov(s)", span,
                                        "write one value per dov, in order: " + "/".join(self.dovs)))
        for dov, idx, v in zip(self.dovs, self._index, parts, strict=True):
            if v not in idx:
                raise CompoError(Diagnostic("E113", f"world `{name}`: dov `{dov}` has no value `{v}`", span,
                                            did_you_mean(v, idx) or "its values: " + ", ".join(list(idx)[:12])))
        return World(self.dovs, parts)

    @cached_property
    def rule(self) -> SplitRule | None:
        s = setting(self.universe.settings, "split")
        if s is None:
            return None
        value = py_value(s.value, self.spec)
        p = nested_params(value)
        return SplitRule(dov=str(p.dov), value=str(p.value), keep=int(p.keep))  # type: ignore[attr-defined]

    def split(self, world: World) -> Split:
        u = self.universe
        if u.train:
            return "train" if any(p.matches(world.values) for p in u.train) else "holdout"
        if any(p.matches(world.values) for p in u.holdout):
            return "holdout"
        rule = self.rule
        if rule is not None and world.value(rule.dov) == rule.value:
            # keep the first `keep` worlds with this value for training: the world's
            # rank among them is its position in the product of the other DoVs
            i = self.dovs.index(rule.dov)
            rank = 0
            for j, (idx, v) in enumerate(zip(self._index, world.values, strict=True)):
                if j != i:
                    rank = rank * len(idx) + idx[v]
            return "train" if rank < rule.keep else "holdout"
        return "train"

    def iter_split(self, split: Split) -> Iterator[World]:
        return (w for w in self if self.split(w) == split)


def universes(spec: ir.Spec) -> list[ir.Universe]:
    return [d for d in spec.decls if isinstance(d, ir.Universe)]
