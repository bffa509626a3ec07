"""The state the compiler passes thread through: the IR plus what each pass proved.

`Compilation` is frozen; a pass returns a copy with the fields it fills
(`dataclasses.replace`). Every field after `spec` starts as None and is set by
exactly one pass, so `--dump-after PASS` can print what that pass added.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from compodsl import ir
from compodsl.errors import Diagnostic

if TYPE_CHECKING:
    from compodsl.passes.build_dags import ModuleGraph
    from compodsl.passes.check_coverage import Coverage
    from compodsl.passes.enumerate_worlds import WorldTable
    from compodsl.passes.infer_shapes import ShapeTable
    from compodsl.passes.resolve_splits import SplitPlan
    from compodsl.passes.type_arithmetic import ExprTypes


@dataclass(frozen=True)
class Compilation:
    spec: ir.Spec
    universe_name: str | None = None
    worlds: WorldTable | None = None
    splits: SplitPlan | None = None
    coverage: Coverage | None = None
    graph: ModuleGraph | None = None
    shapes: ShapeTable | None = None
    types: ExprTypes | None = None
    warnings: tuple[Diagnostic, ...] = field(default=())

    def with_(self, **changes: Any) -> Compilation:
        return dataclasses.replace(self, **changes)

    def need_worlds(self) -> WorldTable:
        assert self.worlds is not None, "pass order: enumerate_worlds first"
        return self.worlds

    def need_splits(self) -> SplitPlan:
        assert self.splits is not None, "pass order: resolve_splits first"
        return self.splits

    def need_graph(self) -> ModuleGraph:
        assert self.graph is not None, "pass order: build_dags first"
        return self.graph

    def need_shapes(self) -> ShapeTable:
        assert self.shapes is not None, "pass order: infer_shapes first"
        return self.shapes


_INDEX: dict[int, tuple[ir.Spec, dict[str, Any]]] = {}


def find(spec: ir.Spec, path: str) -> Any:
    """`spec.lookup(path)` through a per-file name index: `Spec.lookup` scans the
    declarations, which makes per-value lookups quadratic in large universes."""
    head, _, rest = path.partition(".")
    if rest and head in spec.library:
        return find(spec.library[head], rest)
    hit = _INDEX.get(id(spec))
    if hit is None or hit[0] is not spec:
        index: dict[str, Any] = {}
        for d in spec.named():
            index.setdefault(d.name, d)
        hit = (spec, index)
        _INDEX[id(spec)] = hit
    return hit[1].get(path)
