"""The compiler's middle end: named passes, listed once, in order.

Each pass is a pure function `Compilation -> Compilation` that fills one field
(or raises `CompileError` with every diagnostic it found); `DUMPS` prints what
a pass added, for `compodsl compile SPEC --dump-after PASS`. `run` applies
them in order, optionally stopping after one and optionally checking the
invariants (`compodsl.passes.invariants`) after each, as the tests do.
"""

from __future__ import annotations

from collections.abc import Callable

from compodsl import ir
from compodsl.errors import CompileError, Diagnostic, did_you_mean
from compodsl.passes import (
    build_dags,
    check_coverage,
    enumerate_worlds,
    infer_shapes,
    resolve_splits,
    type_arithmetic,
)
from compodsl.passes.state import Compilation

Pass = Callable[[Compilation], Compilation]

PASSES: tuple[tuple[str, Pass, Callable[[Compilation], str]], ...] = (
    ("enumerate_worlds", enumerate_worlds.enumerate_worlds, enumerate_worlds.dump),
    ("resolve_splits", resolve_splits.resolve_splits, resolve_splits.dump),
    ("check_coverage", check_coverage.check_coverage, check_coverage.dump),
    ("build_dags", build_dags.build_dags, build_dags.dump),
    ("infer_shapes", infer_shapes.infer_shapes, infer_shapes.dump),
    ("type_arithmetic", type_arithmetic.type_arithmetic, type_arithmetic.dump),
)

NAMES = tuple(name for name, _, _ in PASSES)


def dump_of(name: str) -> Callable[[Compilation], str]:
    for n, _, d in PASSES:
        if n == name:
            return d
    raise CompileError(Diagnostic("E300", f"no pass named `{name}`", None,
                                  did_you_mean(name, NAMES) or "passes: " + ", ".join(NAMES)))


def run(spec: ir.Spec, universe: str | None = None, until: str | None = None,
        check: bool = False) -> Compilation:
    """Run the passes in order (up to and including `until`)."""
    if until is not None:
        dump_of(until)
    c = Compilation(spec, universe_name=universe)
    for name, fn, _ in PASSES:
        c = fn(c)
        if check:
            from compodsl.passes.invariants import check_invariants

            check_invariants(c, name)
        if name == until:
            break
    return c
