"""Pass 4, module DAGs: how module families feed each other, checked acyclic.

Takes the module families, returns a `ModuleGraph` (networkx): an edge
`task -> robot` when `robot` reads `task`'s output, plus observation and
embedding sources. The family graph is built once; a world's DAG is the family
graph with each family replaced by its member for the world's value
(`world_graph`), built on demand in time proportional to the families. A
cycle is a diagnostic listing the cycle with each module's span; the root is
the one family whose output is `action`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import networkx as nx

from compodsl import ir
from compodsl.errors import CompileError, DiagnosticSink, did_you_mean
from compodsl.passes.check_coverage import Family
from compodsl.passes.state import Compilation
from compodsl.worlds import World

OBS_ROOTS = ("obs", "ref", "demo", "episode")


@dataclass(frozen=True)
class Source:
    """One input of a module family: an observation path, another family's
    output, or an arithmetic expression over embeddings."""

    kind: str  # "obs" | "module" | "expr"
    name: str  # `obs.image`, the producing family's name, or the expression's text
    value: ir.Value


@dataclass(frozen=True)
class ModuleGraph:
    graph: nx.DiGraph  # families, plus `obs.*` and `embedding:*` source nodes
    order: tuple[str, ...]  # families, producers first
    root: str
    inputs: dict[str, tuple[Source, ...]]
    families: dict[str, Family]

    def family_graph(self) -> nx.DiGraph:
        return self.graph.subgraph(self.order).copy()

    def world_graph(self, world: World) -> nx.DiGraph:
        """The module DAG of one world: nodes are bank members such as `task[red]`."""
        g = nx.DiGraph()
        label = {n: self.member_label(n, world) for n in self.order}
        for n in self.order:
            g.add_node(label[n], family=n, key=self.families[n].key(self.member_value(n, world)))
        for a, b in self.family_graph().edges:
            g.add_edge(label[a], label[b])
        return g

    def member_value(self, family: str, world: World) -> str | None:
        d = self.families[family].dov
        return None if d is None else world.value(d)

    def member_label(self, family: str, world: World) -> str:
        return self.families[family].label(self.member_value(family, world))


def expr_text(v: ir.Value) -> str:
    if isinstance(v, ir.Ref):
        return v.text
    if isinstance(v, ir.Number):
        return str(v.value)
    if isinstance(v, ir.BinOp):
        return f"{expr_text(v.left)} {v.op} {expr_text(v.right)}"
    if isinstance(v, ir.Neg):
        return f"-{expr_text(v.operand)}"
    if isinstance(v, ir.Call):
        return f"{v.fn}(" + ", ".join(expr_text(a) for a in v.args) + ")"
    return v.kind


def embedding_calls(v: ir.Value) -> Iterator[ir.Call]:
    """Calls of declared embeddings (`phi(x)`) in a module input expression."""
    return (c for c in ir.calls(v) if c.declared)


def build_dags(c: Compilation) -> Compilation:
    cov = c.coverage
    assert cov is not None, "pass order: check_coverage first"
    sink = DiagnosticSink()
    fams = {f.name: f for f in cov.families}
    producers: dict[str, Family] = {}
    for f in cov.families:
        if f.decl.output in producers:
            sink.error("E320", f"modules `{producers[f.decl.output].name}` and `{f.name}` both output "
                       f"`{f.decl.output}`", f.decl.span, "give each module output its own name")
        producers[f.decl.output] = f
    g = nx.DiGraph()
    inputs: dict[str, tuple[Source, ...]] = {}
    for f in cov.families:
        g.add_node(f.name, kind="module", dov=f.dov, output=f.decl.output)
        srcs = []
        for v in f.decl.inputs:
            if isinstance(v, ir.Ref) and v.target in OBS_ROOTS:
                srcs.append(Source("obs", v.text, v))
                g.add_node(v.text, kind="obs")
                g.add_edge(v.text, f.name)
            elif isinstance(v, ir.Ref) and not v.attrs and v.target in producers:
                p = producers[v.target]
                srcs.append(Source("module", p.name, v))
                g.add_edge(p.name, f.name, via=v.target)
            elif isinstance(v, ir.Ref):
                sink.error("E321", f"module `{f.name}` reads `{v.text}`, which is neither an observation nor a "
                           "module output", v.span,
                           did_you_mean(v.text, list(producers) + ["obs.intrinsic", "obs.extrinsic"]))
            else:
                srcs.append(Source("expr", expr_text(v), v))
                for call in embedding_calls(v):
                    node = f"embedding:{call.fn}"
                    g.add_node(node, kind="embedding")
                    g.add_edge(node, f.name)
        inputs[f.name] = tuple(srcs)
    sink.raise_if_any(CompileError)
    fg = g.subgraph(list(fams)).copy()
    try:
        cycle = nx.find_cycle(fg)
    except nx.NetworkXNoCycle:
        cycle = []
    if cycle:
        names = [a for a, _ in cycle] + [cycle[0][0]]
        listing = "; ".join(f"`{n}` at {fams[n].decl.span}" for n in names[:-1])
        sink.error("E322", "module cycle: " + " -> ".join(names) + f" ({listing})", fams[names[0]].decl.span,
                   "a module may not depend on its own output; break the cycle by removing one of these inputs")
        sink.raise_if_any(CompileError)
    roots = [f for f in cov.families if f.decl.output == "action"]
    if not cov.families:  # an embedding-only program (metric learning): no policy DAG
        return c.with_(graph=ModuleGraph(g, (), "", inputs, fams))
    if not roots:  # no action (e.g. a Q-function): the one module nothing else reads
        roots = [f for f in cov.families if fg.out_degree(f.name) == 0] if len(cov.families) else []
        roots = roots if len(roots) == 1 else []
    if len(roots) != 1:
        span = roots[1].decl.span if len(roots) > 1 else None
        sink.error("E323", f"the policy needs exactly one module with output `action`, found {len(roots)}", span,
                   "end the policy's last module with `-> action`")
        sink.raise_if_any(CompileError)
    root = roots[0].name
    order = tuple(nx.lexicographical_topological_sort(fg))
    warnings = list(c.warnings)
    for f in cov.families:
        if f.name != root and not nx.has_path(fg, f.name, root):
            from compodsl.errors import Diagnostic
            warnings.append(Diagnostic("W324", f"module `{f.name}` does not feed the action", f.decl.span,
                                       "use its output in another module or delete it", severity="warning"))
    graph = ModuleGraph(g, order, root, inputs, fams)
    return c.with_(graph=graph, warnings=tuple(warnings))


def dump(c: Compilation) -> str:
    m = c.need_graph()
    lines = [f"families in order: {' -> '.join(m.order)} (root `{m.root}`)"]
    for n in m.order:
        ins = ", ".join(f"{s.name}" for s in m.inputs[n])
        lines.append(f"  {m.families[n].label(m.families[n].dov and '*')} <- {ins}")
    return "\n".join(lines)
