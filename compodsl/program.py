"""`compile(spec) -> Program`: the checked program and its lowerings.

`compile` runs the passes (`compodsl.passes`) once; the Program answers
questions about the worlds without materialising them and lowers lazily: the
torch `ModuleBank` is built on first use, one network per (DoV, value), and
`policy(world)` composes bank modules by identity. Environments come from the
backends (`compodsl.envs.make_env`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Sequence
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, overload

from compodsl import ir
from compodsl.errors import warn
from compodsl.passes import run
from compodsl.passes.state import Compilation
from compodsl.worlds import Split, World

if TYPE_CHECKING:
    import torch.nn as nn

    from compodsl.lower.bank import ModuleBank
    from compodsl.lower.grouped import GroupedPolicy
    from compodsl.lower.policy import WorldPolicy


class Worlds(Sequence[World]):
    """The worlds of the program's universe, lazily (a 10^9-world universe is fine)."""

    def __init__(self, program: Program) -> None:
        self._p = program
        self._space = program.compilation.need_worlds().space

    def __len__(self) -> int:
        return len(self._space)

    @overload
    def __getitem__(self, i: int) -> World: ...

    @overload
    def __getitem__(self, i: slice) -> Sequence[World]: ...

    def __getitem__(self, i: int | slice) -> World | Sequence[World]:
        if isinstance(i, slice):
            return [self._space.at(j) for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        return self._space.at(i)

    def __iter__(self) -> Iterator[World]:
        return iter(self._space)

    def split(self, split: Split) -> Iterator[World]:
        plan = self._p.compilation.need_splits()
        return (w for w in self._space if plan.split(w) == split)


class Program:
    """A compiled spec: worlds, splits, module graph and shapes, and its lowerings."""

    def __init__(self, compilation: Compilation, seed: int = 0) -> None:
        self.compilation = compilation
        self.spec = compilation.spec
        self.seed = seed
        self._bank: ModuleBank | None = None

    @property
    def universe(self) -> ir.Universe:
        return self.compilation.need_worlds().universe

    @cached_property
    def worlds(self) -> Worlds:
        return Worlds(self)

    def world(self, world: str | World) -> World:
        return world if isinstance(world, World) else self.compilation.need_worlds().space.world(world)

    def split(self, world: str | World) -> Split:
        return self.compilation.need_splits().split(self.world(world))

    def train_worlds(self) -> list[World]:
        return list(self.worlds.split("train"))

    def holdout_worlds(self) -> list[World]:
        return list(self.worlds.split("holdout"))

    @cached_property
    def spec_sha256(self) -> str:
        """Hash of the canonical IR (with imported files), stable across layout changes."""
        def dump(s: ir.Spec) -> Any:
            return {"spec": s.model_dump(mode="json"),
                    "library": {k: dump(v) for k, v in sorted(s.library.items())}}
        return hashlib.sha256(json.dumps(dump(self.spec), sort_keys=True).encode()).hexdigest()

    # ---- torch lowering -------------------------------------------------------------
    @property
    def bank(self) -> ModuleBank:
        if self._bank is None:
            from compodsl.lower.bank import ModuleBank

            self._bank = ModuleBank.build(self, seed=self.seed)
        return self._bank

    def new_bank(self, seed: int) -> ModuleBank:
        """A fresh bank with other initial weights (e.g. the `random` baseline)."""
        from compodsl.lower.bank import ModuleBank

        return ModuleBank.build(self, seed=seed)

    def policy(self, world: str | World, bank: ModuleBank | None = None) -> WorldPolicy:
        """The world's policy network: bank modules composed by identity."""
        from compodsl.lower.policy import WorldPolicy

        return WorldPolicy(self, self.world(world), bank or self.bank)

    def grouped(self, worlds: Sequence[str | World], bank: ModuleBank | None = None) -> GroupedPolicy:
        """Mixed-world execution: each bank module runs once per step on all its samples."""
        from compodsl.lower.grouped import GroupedPolicy

        return GroupedPolicy(self, [self.world(w) for w in worlds], bank or self.bank)

    def make_env(self, world: str | World, backend: str = "mujoco", **options: Any) -> Any:
        """A gymnasium env of one world, from the backend plugin (compodsl.envs)."""
        from compodsl.envs import make_env

        return make_env(self.spec, self.world(world), backend, universe=self.universe.name, **options)

    def module_count(self) -> int:
        cov = self.compilation.coverage
        assert cov is not None
        return cov.module_count

    def modules(self) -> dict[str, nn.Module]:
        return dict(self.bank.members.items())


def compile(spec: ir.Spec | str | Path, universe: str | None = None, seed: int = 0) -> Program:  # noqa: A001
    """Check a spec with every pass and return its Program (no torch yet); the passes'
    warnings are issued as `CompoWarning`s (and kept in `Program.compilation.warnings`)."""
    if not isinstance(spec, ir.Spec):
        import compodsl

        spec = compodsl.load(spec)
    compilation = run(spec, universe=universe)
    for w in compilation.warnings:
        warn(w)
    return Program(compilation, seed=seed)
