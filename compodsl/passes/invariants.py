"""Invariants of the compiler state, checked after every pass in tests.

A violation is a compiler bug, not a user error, so it is an AssertionError
naming the pass after which it appeared. Checks are cheap: per DoV value and
per family, with per-world checks only on small universes.
"""

from __future__ import annotations

import networkx as nx

from compodsl.passes.state import Compilation

SMALL = 5000  # universes up to this many worlds are also checked world by world


def check_invariants(c: Compilation, after: str) -> None:
    def ok(cond: bool, what: str) -> None:
        if not cond:
            raise AssertionError(f"invariant broken after pass `{after}`: {what}")

    w = c.worlds
    if w is not None:
        size = 1
        for d in w.dovs:
            ok(len(d.values) > 0, f"dov `{d.name}` has no values")
            ok(len(set(d.values)) == len(d.values), f"dov `{d.name}` repeats a value")
            size *= len(d.values)
        ok(size == w.size, "world count is not the product of the dov sizes")
    s = c.splits
    if s is not None and w is not None:
        ok(s.count("train") + s.count("holdout") == w.size, "train + holdout != worlds")
        if w.size <= SMALL:
            n_train = 0
            for world in w.space:
                got = s.split(world)
                ok(got == w.space.split(world), f"split of `{world.name}` disagrees with WorldSpace")
                n_train += got == "train"
            ok(n_train == s.count("train"), "counted training worlds disagree with enumeration")
    cov = c.coverage
    if cov is not None and w is not None:
        for f in cov.families:
            info = w.dov(f.dov) if f.dov is not None else None
            vals: tuple[str | None, ...] = info.values if info is not None else (None,)
            for v in vals:
                ok(cov.trained.get((f.name, v), 0) > 0, f"module `{f.label(v)}` untrained but not reported")
    g = c.graph
    if g is not None:
        fg = g.family_graph()
        ok(nx.is_directed_acyclic_graph(fg), "family graph has a cycle")
        ok(set(g.order) == set(g.families), "order does not list every family")
        pos = {n: i for i, n in enumerate(g.order)}
        ok(all(pos[a] < pos[b] for a, b in fg.edges), "order is not topological")
        ok(g.root == g.order[-1] or not nx.has_path(fg, g.root, g.order[-1]), "root feeds another module")
    t = c.shapes
    if t is not None and g is not None and w is not None:
        ok(set(t.families) == set(g.order), "a family has no shapes")
        for name, fs in t.families.items():
            for m in fs.members.values():
                ok(len(m.inputs) == len(fs.input_names), f"`{name}`: inputs and names differ in number")
                ok(len(m.layers) == len(fs.pipeline.layers), f"`{name}`: a layer has no input shape")
        root = t.families[g.root]
        rd = w.robot_dov
        if rd is not None and root.family.dov == rd.name:
            for v in rd.values:
                ok(root.member(v).out == (t.robots[v].actions,), f"policy output of robot `{v}` is not its action")
    ty = c.types
    if ty is not None:
        for k in ty.constraints:
            ok(k.lhs == k.rhs, f"constraint `{k.name}` sides differ")
