"""`compodsl summary`: the reports of many runs as one table over seeds.

Takes finished run folders (or their `report.json`), groups them by spec file name,
backend and budget, and gives for every (world, split, method) of a group the mean, sample
standard deviation, minimum and maximum of the metric over the group's seeds; each
held-out world's baselines as multiples of its composed mean; and, for a spec run
on several backends, the ratio of their held-out composed means. In the Chapter 3
results the spread between seeds is larger than the difference between backends,
so a table over runs has to show it (docs/results/chapter3.md).
"""

from __future__ import annotations

import difflib
import json
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any


class SummaryError(ValueError):
    """A run folder without a readable report, or two runs of one seed in a group."""


@dataclass(frozen=True)
class Row:
    world: str
    split: str
    method: str
    metric: str
    mean: float
    std: float | None  # sample standard deviation; None for a single run
    min: float
    max: float
    values: tuple[float, ...]  # in the group's seed order (a method some runs lack has fewer)


@dataclass(frozen=True)
class Group:
    spec: str  # the spec's file name
    backend: str
    budget: str
    seeds: tuple[int, ...]
    spec_paths: tuple[str, ...]  # as the runs were given it
    spec_sha256: tuple[str, ...]  # more than one: the spec changed between the runs
    runs: tuple[str, ...]
    rows: tuple[Row, ...]

    def row(self, world: str, method: str) -> Row | None:
        return next((r for r in self.rows if r.world == world and r.method == method), None)

    def held_out(self) -> list[str]:
        return list(dict.fromkeys(r.world for r in self.rows if r.split == "holdout"))

    def multiples(self, world: str) -> dict[str, float]:
        """Each other method's mean on `world` as a multiple of composed's (> 1: worse than composed)."""
        composed = self.row(world, "composed")
        if composed is None or composed.mean == 0:
            return {}
        return {r.method: r.mean / composed.mean for r in self.rows
                if r.world == world and r.method != "composed"}


@dataclass(frozen=True)
class BackendRatio:
    spec: str
    budget: str
    world: str
    backend: str
    against: str
    ratio: float  # backend's held-out composed mean / against's

    def line(self) -> str:
        return f"{self.spec} ({self.budget}), held out {self.world}: {self.backend} / {self.against} = {self.ratio:.2f}"


def load_reports(paths: Iterable[Path]) -> list[tuple[str, dict[str, Any]]]:
    out = []
    for p in paths:
        if not p.exists():
            beside = [q.name for q in p.parent.iterdir() if q.is_dir() or q.suffix == ".json"] if p.parent.is_dir() else []
            near = difflib.get_close_matches(p.name, beside, n=5, cutoff=0.5)
            hint = f"; did you mean {', '.join(str(p.parent / n) for n in near)}?" if near else ""
            raise SummaryError(f"{p}: no such run folder or report{hint}")
        f = p / "report.json" if p.is_dir() else p
        try:
            rep = json.loads(f.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise SummaryError(f"{p}: no report.json (a run that has not finished? `compodsl run ... --resume` "
                               "continues it)") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise SummaryError(f"{f}: not a readable report ({e})") from None
        if not isinstance(rep, dict) or not {"spec", "backend", "budget", "seed", "results"} <= set(rep):
            raise SummaryError(f"{f}: not a `compodsl run` report (it needs spec, backend, budget, seed, results)")
        out.append((str(p), rep))
    return out


def summarize(reports: Sequence[tuple[str, dict[str, Any]]]) -> list[Group]:
    """One group per (spec file name, backend, budget), in the order first met; runs within a
    group by seed. The file name, not its path: a run from a copy of the spec folder is the same spec
    (a changed spec shows as a second spec_sha256)."""
    grouped: dict[tuple[str, str, str], list[tuple[str, dict[str, Any]]]] = {}
    for where, rep in reports:
        grouped.setdefault((Path(rep["spec"]).name, rep["backend"], rep["budget"]), []).append((where, rep))
    groups = []
    for (spec, backend, budget), members in grouped.items():
        members.sort(key=lambda m: m[1]["seed"])
        seeds = [m[1]["seed"] for m in members]
        twice = sorted({s for s in seeds if seeds.count(s) > 1})
        if twice:
            clashes = "; ".join(f"seed {s}: " + ", ".join(w for w, rep in members if rep["seed"] == s) for s in twice)
            raise SummaryError(f"{spec} on {backend} ({budget}): more than one run of a seed ({clashes}); "
                               "pass one run per seed (runs of the same spec from two trees: summarise each apart)")
        cells: dict[tuple[str, str], list[float]] = {}
        meta: dict[tuple[str, str], tuple[str, str]] = {}
        for _, rep in members:
            for r in rep["results"]:
                key = (r["world"], r["method"])
                cells.setdefault(key, []).append(float(r["value"]))
                meta.setdefault(key, (r["split"], r["metric"]))
        rows = tuple(Row(w, meta[(w, m)][0], m, meta[(w, m)][1], statistics.fmean(v),
                         statistics.stdev(v) if len(v) > 1 else None, min(v), max(v), tuple(v))
                     for (w, m), v in cells.items())
        shas = tuple(dict.fromkeys(str(rep.get("spec_sha256", "")) for _, rep in members))
        paths = tuple(dict.fromkeys(str(rep["spec"]) for _, rep in members))
        groups.append(Group(spec, backend, budget, tuple(seeds), paths, shas, tuple(w for w, _ in members), rows))
    return groups


def backend_ratios(groups: Sequence[Group]) -> list[BackendRatio]:
    """For a spec and budget run on several backends: each later backend's held-out composed
    mean against the first backend's (the order the groups came in)."""
    out = []
    for g in groups:
        first = next(f for f in groups if f.spec == g.spec and f.budget == g.budget)
        if first is g:
            continue
        for w in g.held_out():
            a, b = g.row(w, "composed"), first.row(w, "composed")
            if a is not None and b is not None and b.mean > 0:
                out.append(BackendRatio(g.spec, g.budget, w, g.backend, first.backend, a.mean / b.mean))
    return out


def to_json(groups: Sequence[Group]) -> dict[str, Any]:
    return {"groups": [asdict(g) | {"multiples": {w: g.multiples(w) for w in g.held_out()}} for g in groups],
            "backend_ratios": [asdict(r) for r in backend_ratios(groups)]}


def cell(r: Row | None) -> str:
    if r is None:
        return "—"
    return f"{r.mean:.3f}" if r.std is None else f"{r.mean:.3f} ± {r.std:.3f}"


def table(g: Group) -> tuple[list[str], list[tuple[str, str, list[str]]]]:
    """A group's table, shared by every output: its methods (columns, in the order first met) and,
    per world, (world, split, one `cell` per method)."""
    methods = list(dict.fromkeys(r.method for r in g.rows))
    splits: dict[str, str] = {}
    for r in g.rows:
        splits.setdefault(r.world, r.split)
    return methods, [(w, split, [cell(g.row(w, m)) for m in methods]) for w, split in splits.items()]


def title(g: Group) -> str:
    return f"{g.spec} on {g.backend} ({g.budget}), seeds {', '.join(map(str, g.seeds))}"


def to_markdown(groups: Sequence[Group]) -> str:
    """The tables as GitHub markdown (mean ± sample sd over seeds; held-out rows in bold)."""
    parts = []
    for g in groups:
        methods, rows = table(g)
        lines = [f"### {title(g)}", "",
                 f"{g.rows[0].metric if g.rows else ''}, mean ± sample sd over {len(g.seeds)} runs", "",
                 "| world | split | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
        for w, split, cells in rows:
            if split == "holdout":
                cells = [f"**{c}**" if c != "—" else c for c in cells]
            lines.append(f"| {w} | {split} | " + " | ".join(cells) + " |")
        lines += ["", *describe(g)]
        parts.append("\n".join(lines))
    parts += [r.line() for r in backend_ratios(groups)]
    return "\n\n".join(parts) + "\n"


def describe(g: Group) -> list[str]:
    """The lines under a group's table: held-out multiples, and a spec file that changed."""
    lines = []
    for w in g.held_out():
        m = g.multiples(w)
        if m:
            lines.append(f"held out {w}: composed {cell(g.row(w, 'composed'))}; "
                         + ", ".join(f"{k} {v:.1f}×" for k, v in m.items()) + " worse")
    if len(g.spec_sha256) > 1:
        lines.append(f"note: {len(g.spec_sha256)} versions of the spec among these runs (their spec_sha256 differs)")
    return lines
