"""Figures of a compiled program: the module DAG and the world grid.

`write_graph(compilation, path)` writes `.dot` text directly, or `.png` /
`.svg` drawn with matplotlib (no system graphviz). The left panel is the
module bank as a DAG: observation sources, then one column per module family
in DAG order, one box per member; an edge joins two members that some world
composes, solid when a training world does and dashed red when only held-out
worlds do, so a member used by several worlds is visibly one shared box with
several edges. The right panel is the DoV grid with training and held-out
worlds marked. Large DoVs are clipped to their first values, with a count.
"""

from __future__ import annotations

import itertools
from pathlib import Path

from compodsl.passes.state import Compilation
from compodsl.worlds import World

MAX_VALUES = 8  # members drawn per family
MAX_GRID = 24  # values drawn per grid axis

TRAIN_COLOR = "#4c72b0"
HOLDOUT_COLOR = "#dd8452"


def _members(c: Compilation, family: str) -> tuple[list[str | None], int]:
    fam = c.need_graph().families[family]
    if fam.dov is None:
        return [None], 0
    info = c.need_worlds().dov(fam.dov)
    assert info is not None
    return list(info.values[:MAX_VALUES]), max(0, len(info.values) - MAX_VALUES)


def member_edges(c: Compilation) -> dict[tuple[str, str], bool]:
    """(producer member, consumer member) -> composed by some training world."""
    g = c.need_graph()
    plan = c.need_splits()
    worlds = c.need_worlds()
    shown = {f: set(_members(c, f)[0]) for f in g.order}
    edges: dict[tuple[str, str], bool] = {}
    for a, b in g.family_graph().edges:
        fa, fb = g.families[a], g.families[b]
        for va, vb in itertools.product(shown[a], shown[b]):
            if fa.dov is not None and fa.dov == fb.dov and va != vb:
                continue
            fix: dict[str, str] = {}
            if fa.dov is not None and va is not None:
                fix[fa.dov] = va
            if fb.dov is not None and vb is not None:
                fix[fb.dov] = vb
            trained = _any_train(c, fix)
            edges[(fa.label(va), fb.label(vb))] = trained
    del plan, worlds
    return edges


def _any_train(c: Compilation, fix: dict[str, str]) -> bool:
    plan = c.need_splits()
    w = c.need_worlds()
    dovs = w.space.dovs
    if len(fix) <= 1:
        if not fix:
            return plan.count("train") > 0
        (d, v), = fix.items()
        return plan.trains(dovs.index(d), w.space.values[dovs.index(d)].index(v))
    # Two fixed DoVs: check the worlds over the others (small in drawn figures).
    rest = [d for d in w.dovs if d.name not in fix]
    for combo in itertools.islice(itertools.product(*[d.values for d in rest]), 10_000):
        vals = dict(zip([d.name for d in rest], combo, strict=True)) | fix
        if plan.split(World(dovs, tuple(vals[d] for d in dovs))) == "train":
            return True
    return False


def to_dot(c: Compilation) -> str:
    g = c.need_graph()
    lines = ["digraph modules {", "  rankdir=LR;", '  node [shape=box, style="rounded,filled", '
             'fillcolor="#eef2f8", fontname="Helvetica"];']
    obs = [n for n in g.graph.nodes if g.graph.nodes[n].get("kind") in ("obs", "embedding")]
    for n in obs:
        lines.append(f'  "{n}" [shape=note, fillcolor="#f2f2f2"];')
    for f in g.order:
        members, more = _members(c, f)
        fam = g.families[f]
        lines.append(f'  subgraph "cluster_{f}" {{')
        dov = f"[{fam.dov}]" if fam.dov else " (shared)"
        lines.append(f'    label="{f}{dov} -> {fam.decl.output}";')
        for v in members:
            lines.append(f'    "{fam.label(v)}";')
        if more:
            lines.append(f'    "{f}_more" [label="... {more} more", shape=plaintext, style=""];')
        lines.append("  }")
    for n in obs:
        for f in g.graph.successors(n):
            for v in _members(c, f)[0]:
                lines.append(f'  "{n}" -> "{g.families[f].label(v)}" [color="#999999"];')
    for (a, b), trained in member_edges(c).items():
        style = "" if trained else ' [style=dashed, color="#c44e52", label="held out"]'
        lines.append(f'  "{a}" -> "{b}"{style};')
    lines.append("}")
    return "\n".join(lines) + "\n"


def draw(c: Compilation, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch, Patch

    g = c.need_graph()
    w = c.need_worlds()
    fig, (ax, gx) = plt.subplots(1, 2, figsize=(13, 5.2), gridspec_kw={"width_ratios": [1.35, 1]})
    # ---- module DAG ----------------------------------------------------------------
    # Layered layout: a family's column is its depth in the DAG; an observation
    # source sits one column before its first consumer, below that column's members.
    depth: dict[str, int] = {}
    for f in g.order:
        preds = [p for p in g.graph.predecessors(f) if p in g.families]
        depth[f] = 1 + max((depth[p] for p in preds), default=0)
    ncols = 1 + max(depth.values())
    columns: list[list[str]] = [[] for _ in range(ncols)]
    titles: list[list[str]] = [[] for _ in range(ncols)]
    more_note: dict[int, int] = {}
    for f in g.order:
        members, more = _members(c, f)
        columns[depth[f]].extend(g.families[f].label(v) for v in members)
        fam = g.families[f]
        titles[depth[f]].append(f"{fam.name}, one per {fam.dov}" if fam.dov else f"{fam.name} (shared)")
        if more:
            more_note[depth[f]] = more
    obs = [n for n in g.graph.nodes if g.graph.nodes[n].get("kind") in ("obs", "embedding")]
    for n in obs:
        columns[min(depth[f] for f in g.graph.successors(n)) - 1].append(n)
    titles[0].insert(0, "observations")
    pos: dict[str, tuple[float, float]] = {}
    height = max(len(column) for column in columns)
    for i, column in enumerate(columns):
        for j, node in enumerate(column):
            pos[node] = (i * 3.0, (height - 1) / 2 - j)
    bw, bh = 1.9, 0.62
    for node, (x, y) in pos.items():
        is_obs = node in obs
        ax.add_patch(FancyBboxPatch((x - bw / 2, y - bh / 2), bw, bh, boxstyle="round,pad=0.05",
                                    fc="#f2f2f2" if is_obs else "#dfe8f5", ec="#777777" if is_obs else TRAIN_COLOR,
                                    lw=1.0 if is_obs else 1.4))
        ax.text(x, y, node, ha="center", va="center", fontsize=9, family="monospace")

    def arrow(a: str, b: str, **kw: object) -> None:
        (x0, y0), (x1, y1) = pos[a], pos[b]
        ax.add_patch(FancyArrowPatch((x0 + bw / 2, y0), (x1 - bw / 2, y1), arrowstyle="-|>", mutation_scale=10,
                                     shrinkA=2, shrinkB=2, **kw))  # type: ignore[arg-type]

    for n in obs:
        for f in g.graph.successors(n):
            for v in _members(c, f)[0]:
                arrow(n, g.families[f].label(v), color="#aaaaaa", lw=0.7)
    for (a, b), trained in member_edges(c).items():
        if trained:
            arrow(a, b, color=TRAIN_COLOR, lw=1.0, alpha=0.8)
        else:
            arrow(a, b, color="#c44e52", lw=1.4, linestyle="--")
    for i in range(ncols):
        ax.text(i * 3.0, (height - 1) / 2 + 0.75, "\n".join(titles[i]), ha="center", va="bottom", fontsize=10,
                weight="bold")
        if i in more_note:
            ax.text(i * 3.0, -(height - 1) / 2 - 0.8, f"... {more_note[i]} more", ha="center", fontsize=8,
                    color="#555555")
    ax.set_xlim(-1.3, (ncols - 1) * 3.0 + 1.3)
    ax.set_ylim(-(height - 1) / 2 - 1.1, (height - 1) / 2 + 1.3)
    ax.axis("off")
    ax.set_title("module bank: one network per DoV value, shared by every world using it", fontsize=10)
    ax.legend(handles=[Patch(color=TRAIN_COLOR, label="composed in a training world"),
                       Patch(color="#c44e52", label="composed only in held-out worlds")],
              loc="lower center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=8, frameon=False)
    # ---- DoV grid ----------------------------------------------------------------
    _grid(c, gx)
    fig.suptitle(f"universe {w.universe.name}: {w.size} worlds, {c.need_splits().count('holdout')} held out",
                 fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def _grid(c: Compilation, gx: object) -> None:
    import numpy as np
    from matplotlib.axes import Axes
    from matplotlib.colors import ListedColormap

    assert isinstance(gx, Axes)
    w = c.need_worlds()
    plan = c.need_splits()
    dovs = w.dovs
    rows = dovs[0]
    cols = dovs[1] if len(dovs) > 1 else None
    rv = rows.values[:MAX_GRID]
    cv = cols.values[:MAX_GRID] if cols else ("",)
    grid = np.zeros((len(rv), len(cv)))
    names = w.space.dovs
    for i, r in enumerate(rv):
        for j, k in enumerate(cv):
            if len(dovs) <= 2:
                vals = (r,) if cols is None else (r, k)
                grid[i, j] = plan.split(World(names, vals)) == "holdout"
            else:
                # more DoVs: the fraction of held-out worlds over the remaining ones
                rest = [d.values for d in dovs[2:]]
                held = total = 0
                for combo in itertools.islice(itertools.product(*rest), 400):
                    total += 1
                    held += plan.split(World(names, (r, k) + combo)) == "holdout"
                grid[i, j] = held / max(total, 1)
    im = gx.imshow(grid, cmap=ListedColormap([TRAIN_COLOR, HOLDOUT_COLOR]) if len(dovs) <= 2 else "Oranges",
                   vmin=0, vmax=1, aspect="auto")
    if len(dovs) > 2:
        gx.figure.colorbar(im, ax=gx, fraction=0.046, pad=0.04, label="share of worlds held out")
    gx.set_yticks(range(len(rv)), rv, fontsize=9)
    gx.set_xticks(range(len(cv)), cv, fontsize=9, rotation=30 if len(cv) > 6 else 0)
    gx.set_ylabel(rows.name + (f" (first {MAX_GRID} of {len(rows.values)})" if len(rows.values) > MAX_GRID else ""))
    if cols:
        gx.set_xlabel(cols.name + (f" (first {MAX_GRID} of {len(cols.values)})"
                                   if len(cols.values) > MAX_GRID else ""))
    if len(rv) * len(cv) <= 64 and len(dovs) <= 2:
        for i in range(len(rv)):
            for j in range(len(cv)):
                gx.text(j, i, "held out" if grid[i, j] else "train", ha="center", va="center", fontsize=8,
                        color="white")
    gx.set_xticks(np.arange(-0.5, len(cv)), minor=True)
    gx.set_yticks(np.arange(-0.5, len(rv)), minor=True)
    gx.grid(which="minor", color="white", lw=2)
    gx.tick_params(which="minor", length=0)
    extra = "" if len(dovs) <= 2 else f" (shade: held-out share over {', '.join(d.name for d in dovs[2:])})"
    gx.set_title("worlds: train / held out" + extra, fontsize=10)


def write_graph(c: Compilation, path: Path) -> None:
    suffix = path.suffix.lower()
    if suffix == ".dot":
        path.write_text(to_dot(c))
    elif suffix in (".png", ".svg", ".pdf"):
        draw(c, path)
    else:
        raise ValueError(suffix)
