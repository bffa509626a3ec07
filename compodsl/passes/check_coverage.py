"""Pass 3, holdout coverage: every module a held-out world needs is trained.

Takes the `SplitPlan`, returns `Coverage`: for each module family and each
value of its DoV, whether some training world trains that module. The thesis'
condition (§3.3): "some world in the training set must have used robot r_test
and some other world must have performed k_test". An untrained module is a
diagnostic naming a held-out world that needs it, the module, and a fix.
Cost: one box count per (family, value), i.e. per bank module.
"""

from __future__ import annotations

from dataclasses import dataclass

from compodsl import ir
from compodsl.errors import CompileError, DiagnosticSink, did_you_mean
from compodsl.passes.state import Compilation


@dataclass(frozen=True)
class Family:
    """A module family of the policy: one network per value of `dov` (or one shared)."""

    decl: ir.Module
    dov: str | None

    @property
    def name(self) -> str:
        return self.decl.name

    def key(self, value: str | None) -> str:
        """Bank key of one member: `task.red`, or the family name when shared."""
        return self.name if value is None else f"{self.name}.{value}"

    def label(self, value: str | None) -> str:
        return self.name if value is None else f"{self.name}[{value}]"


@dataclass(frozen=True)
class Coverage:
    families: tuple[Family, ...]
    # (family name, value) -> number of training worlds using that module
    trained: dict[tuple[str, str | None], int]

    def family(self, name: str) -> Family:
        for f in self.families:
            if f.name == name:
                return f
        raise KeyError(name)

    @property
    def module_count(self) -> int:
        return len(self.trained)


def families(spec: ir.Spec) -> tuple[Family, ...]:
    return tuple(Family(m, m.dov.target if m.dov is not None else None) for m in spec.of_kind(ir.Module))


def check_coverage(c: Compilation) -> Compilation:
    w = c.need_worlds()
    plan = c.need_splits()
    sink = DiagnosticSink()
    fams = families(c.spec)
    trained: dict[tuple[str, str | None], int] = {}
    for f in fams:
        if f.dov is None:
            trained[(f.name, None)] = plan.count("train")
            continue
        info = w.dov(f.dov)
        if info is None:
            assert f.decl.dov is not None
            sink.error("E306", f"module `{f.name}` is indexed by dov `{f.dov}`, which universe "
                       f"`{w.universe.name}` does not vary", f.decl.dov.span,
                       did_you_mean(f.dov, w.space.dovs) or "its dovs: " + ", ".join(w.space.dovs))
            continue
        i = w.space.dovs.index(f.dov)
        for j, v in enumerate(info.values):
            n = plan.count_with("train", i, j)
            trained[(f.name, v)] = n
            if n == 0:
                world = w.first_with(f.dov, v)
                pattern = plan.covering_pattern(i, j)
                where = pattern.span if pattern is not None else w.universe.span
                fix = (f"remove `{pattern.text}` from `holdout` and hold out single worlds instead"
                       if pattern is not None and "*" in pattern.parts else
                       f"train at least one world with {f.dov}={v}")
                mspan = f.decl.span
                at = f" (declared at {mspan})" if mspan else ""
                sink.error("E310", f"held-out world `{world.name}` needs module `{f.label(v)}`{at}, which no "
                           f"training world trains", where,
                           f"train a world with {f.dov}={v}: {fix}")
    sink.raise_if_any(CompileError)
    return c.with_(coverage=Coverage(fams, trained))


def dump(c: Compilation) -> str:
    cov = c.coverage
    assert cov is not None
    lines = [f"{cov.module_count} bank module(s), every one trained by at least one training world"]
    for f in cov.families:
        members = [(v, n) for (name, v), n in cov.trained.items() if name == f.name]
        shown = ", ".join(f"{f.label(v)}: {n}" for v, n in members[:8])
        more = f", ... ({len(members) - 8} more)" if len(members) > 8 else ""
        lines.append(f"  {f.name}: training worlds per module: {shown}{more}")
    return "\n".join(lines)
