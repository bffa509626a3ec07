"""Reports (runtime stage 5): what a run measured, in the forms people read.

Takes the evaluation results, the training histories, the timings and the
run's identity; writes into the run folder `report.json` (the DESIGN.md
contract), `report.md` (a Table 3.1-shaped table per held-out world with the
thesis' numbers beside ours, and every world's summary), `metrics.csv` (one
row per world, method and test episode), `plots/training_loss.png`,
`plots/evaluation.png` and `manifest.json` (package versions, seeds, the
spec's hashes); for specs with PPO blocks, `learning_curves` in
report.json, a Fig 3.7-shaped table in report.md and
`plots/learning_curves.png`. Everything is written atomically.
"""

from __future__ import annotations

import csv
import hashlib
import io
import platform
import sys
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from compodsl.runtime import files

#: Thesis tables by universe: per test position (random network, wrong task
#: module, composed). reach_positions has no table of its own in the thesis;
#: Table 3.1 (images) is shown beside it for scale (REFERENCE.md).
THESIS: dict[str, tuple[str, list[tuple[float, float, float]]]] = {
    "reach_colors": ("Table 3.1", [(1.16, 2.34, 0.12), (1.29, 1.75, 0.28), (1.35, 1.65, 0.21), (1.29, 2.41, 0.08)]),
    "reach_positions": ("Table 3.1 (images)", [(1.16, 2.34, 0.12), (1.29, 1.75, 0.28), (1.35, 1.65, 0.21),
                                               (1.29, 2.41, 0.08)]),
    "visual_manipulation": ("Table 3.2", [(0.95, 0.95, 0.48), (1.79, 1.14, 0.19), (1.54, 1.27, 0.25),
                                          (0.94, 1.32, 0.23)]),
}
PACKAGES = ("compodsl", "torch", "numpy", "mujoco", "pybullet", "gymnasium", "safetensors", "pydantic", "lark")


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            continue
    return out


def file_hashes(spec: Any) -> dict[str, str]:
    """sha256 of the spec file and of every file it imports, by path."""
    out: dict[str, str] = {}

    def walk(s: Any) -> None:
        p = Path(s.file)
        if str(p) not in out and p.exists():
            out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
        for lib in s.library.values():
            walk(lib)

    walk(spec)
    return out


def metric_name(metric: str, last: int) -> str:
    return f"{metric}(last={last})"


def build_report(identity: dict[str, Any], splits: dict[str, str], evaluations: Sequence[dict[str, Any]],
                 metric: str, methods: Sequence[str], wall: dict[str, float]) -> dict[str, Any]:
    results: list[dict[str, Any]] = []
    reference: list[dict[str, Any]] = []
    for ev in evaluations:
        for method in [*methods, "expert"]:
            vals = ev["values"].get(method)
            if vals is None:
                continue
            row = {"world": ev["world"], "split": splits[ev["world"]], "method": method, "metric": metric,
                   "value": round(float(np.mean(vals)), 6), "episodes": len(vals)}
            (reference if method == "expert" else results).append(row)
    return {**identity, "results": results, "reference": reference,
            "wall_time_s": {k: round(v, 3) for k, v in wall.items()}}


def write_all(out: Path, report: dict[str, Any], evaluations: Sequence[dict[str, Any]],
              histories: Sequence[dict[str, Any]], manifest: dict[str, Any], universe: str,
              methods: Sequence[str]) -> None:
    files.write_json(out / "report.json", report)
    files.write_json(out / "manifest.json", manifest)
    files.write_text(out / "metrics.csv", _csv(report, evaluations))
    files.write_text(out / "report.md", markdown(report, evaluations, universe, methods))
    _plots(out / "plots", report, histories, methods)
    if report.get("learning_curves"):
        _curve_plot(out / "plots" / "learning_curves.png", report["learning_curves"])


#: A run "reaches the cost" when its episode-mean task error falls to this
#: fraction of the error at the episodes' start (for a drawer: half way).
THRESHOLD_FRACTION = 0.5


def learning_curves(finetunes: Sequence[Any], curves: dict[str, list[dict[str, float]]]) -> list[dict[str, Any]]:
    """report.json's `learning_curves`: per PPO block its curve (environment
    steps before each update against the episode-mean task error `cost` and
    the last-5-steps error `final`) and the first step counts at which each
    is at most `THRESHOLD_FRACTION` of the error at the start
    (`steps_to_threshold`, `steps_to_threshold_final`). The episode mean
    counts the approach, when nothing has moved yet, so even the expert's is
    near half the start error (0.14 of 0.30 on manipulation's held-out
    drawer); the final error says where the object ended up."""
    out = []
    for ft in finetunes:
        rows = curves.get(ft.name, [])
        if not rows:
            continue
        start = float(np.mean([r["start"] for r in rows]))
        threshold = THRESHOLD_FRACTION * start
        reached = next((int(r["steps"]) for r in rows if r["cost"] <= threshold), None)
        reached_final = next((int(r["steps"]) for r in rows if r["final"] <= threshold), None)
        out.append({"run": ft.name, "world": ft.worlds[0], "init": ft.init if ft.swap is None else
                    f"wrong:{ft.swap[0]}={ft.swap[1]}", "shaping": ft.shaping,
                    "steps": [int(r["steps"]) for r in rows], "cost": [round(r["cost"], 6) for r in rows],
                    "final": [round(r["final"], 6) for r in rows], "start": round(start, 6),
                    "threshold": round(threshold, 6), "steps_to_threshold": reached,
                    "steps_to_threshold_final": reached_final,
                    "steps_run": int(rows[-1]["steps"] + rows[-1]["batch"]),
                    "first_cost": round(rows[0]["cost"], 6), "best_cost": round(min(r["cost"] for r in rows), 6),
                    "last_cost": round(float(np.mean([r["cost"] for r in rows[-3:]])), 6)})
    return out


def curves_markdown(curves: Sequence[dict[str, Any]]) -> list[str]:
    if not curves:
        return []
    c0 = curves[0]
    lines = [f"## PPO learning curves on `{c0['world']}` (Fig 3.7)", "",
             "Task error (`task_distance()`, metres) of the training episodes, whatever the run's reward: "
             "averaged over each episode (`cost`) and over its last 5 steps (`final`). Steps to threshold: "
             f"environment steps until it is at most {THRESHOLD_FRACTION:g} x the error at the start "
             f"({c0['threshold']:.3f} m).", "", "![learning curves](plots/learning_curves.png)", "",
             "| run | init | shaping | cost: first | best | last 3 updates | final: first | last 3 updates "
             "| steps to threshold: cost | final | steps run |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in curves:
        lines.append(f"| {c['run']} | {c['init']} | {'yes' if c['shaping'] else 'no'} | {c['first_cost']:.3f} "
                     f"| {c['best_cost']:.3f} | {c['last_cost']:.3f} | {c['final'][0]:.3f} "
                     f"| {float(np.mean(c['final'][-3:])):.3f} | {_steps(c['steps_to_threshold'])} "
                     f"| {_steps(c.get('steps_to_threshold_final'))} | {c['steps_run']:,} |")
    return [*lines, ""]


def _steps(n: int | None) -> str:
    return "never" if n is None else f"{n:,}"


def _curve_plot(path: Path, curves: Sequence[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, key, what in ((axes[0], "cost", "episode mean"), (axes[1], "final", "last 5 steps")):
        for c in curves:
            label = f"{c['init']}, {'shaping' if c['shaping'] else 'no shaping'}"
            ax.plot(c["steps"], c[key], label=label)
        ax.axhline(curves[0]["threshold"], color="grey", lw=0.8, ls="--", label="threshold")
        ax.set_xlabel("environment steps")
        ax.set_title(f"task error, {what}")
    axes[0].set_ylabel("metres")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"PPO on {curves[0]['world']} (Fig 3.7)")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _csv(report: dict[str, Any], evaluations: Sequence[dict[str, Any]]) -> str:
    splits = {r["world"]: r["split"] for r in report["results"]}
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["world", "split", "method", "metric", "eval_seed", "position", "episode", "value"])
    for ev in evaluations:
        for method, vals in ev["values"].items():
            for (s, p, e), v in zip(ev["keys"], vals, strict=True):
                w.writerow([ev["world"], splits.get(ev["world"], ""), method, report["results"][0]["metric"],
                            s, p + 1, e, f"{v:.6f}"])
    return buf.getvalue()


def markdown(report: dict[str, Any], evaluations: Sequence[dict[str, Any]], universe: str,
             methods: Sequence[str]) -> str:
    metric = report["results"][0]["metric"] if report["results"] else ""
    lines = [f"# compodsl run: {Path(report['spec']).name}", "",
             f"backend `{report['backend']}`, budget `{report['budget']}`, seed {report['seed']}, "
             f"spec sha256 `{report['spec_sha256'][:16]}…`; metric `{metric}` (metres, lower is better).", ""]
    thesis = THESIS.get(universe)
    cols = [m for m in methods if m != "composed"] + ["composed", "expert"]
    for ev in evaluations:
        if report_split(report, ev["world"]) != "holdout":
            continue
        lines += [f"## Held-out world `{ev['world']}`, per test position", ""]
        if report.get("conditions"):
            lines += [f"The universe has `conditions = {report['conditions']}`: test position i starts from "
                      f"fixed layout i (mod {report['conditions']}), the layout the training worlds' "
                      "demonstrations of condition i started from (guided policy search's protocol); the "
                      "held-out world is new in its robot-task pairing, not in its layouts.", ""]
        head = ["test position", *cols]
        if thesis:
            head += [f"thesis {thesis[0]}: random", "wrong", "composed"]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        positions = sorted({(k[0], k[1]) for k in ev["keys"]})
        for s, p in positions:
            idx = [i for i, k in enumerate(ev["keys"]) if (k[0], k[1]) == (s, p)]
            label = f"{p + 1}" if len({k[0] for k in ev["keys"]}) == 1 else f"{p + 1} (seed {s})"
            cells = [label] + [_fmt(ev["values"], m, idx) for m in cols]
            if thesis and p < len(thesis[1]):
                cells += [f"{x:.2f}" for x in thesis[1][p]]
            elif thesis:
                cells += ["", "", ""]
            lines.append("| " + " | ".join(cells) + " |")
        allidx = list(range(len(ev["keys"])))
        cells = ["**mean**"] + [_fmt(ev["values"], m, allidx) for m in cols]
        if thesis:
            cells += [f"{np.mean([r[i] for r in thesis[1]]):.2f}" for i in range(3)]
        lines.append("| " + " | ".join(cells) + " |")
        if len(allidx) > 1:  # one failed episode of four moves the mean by a quarter of its error
            cells = ["standard error"] + [_se(ev["values"], m) for m in cols]
            lines.append("| " + " | ".join(cells + [""] * (3 if thesis else 0)) + " |")
        lines.append("")
    lines += ["## Every world (mean over test positions)", "",
              "| world | split | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for ev in evaluations:
        allidx = list(range(len(ev["keys"])))
        lines.append(f"| {ev['world']} | {report_split(report, ev['world'])} | " +
                     " | ".join(_fmt(ev["values"], m, allidx) for m in cols) + " |")
    lines += ["", "![evaluation](plots/evaluation.png)", "",
              "## Training", "",
              "Training and validation loss per epoch. The loss rises at each DAgger round (dotted): the "
              "round adds the policy's own states, relabelled by the expert, which are harder to fit than "
              "the expert's.", "", "![training loss](plots/training_loss.png)", "",
              *curves_markdown(report.get("learning_curves", []))]
    if report.get("final_frames"):
        lines += ["## Final frames of the held-out episodes (Fig 3.9)", "",
                  "Methods across, test positions down; each frame is the last of that test episode.", "",
                  f"![final frames]({report['final_frames']})", ""]
    wall = report.get("wall_time_s", {})
    lines += ["## Where the wall time went", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in wall.items()]
    lines += ["", "`wrong:<dov>=<value>` is not run on worlds whose own value it is; `expert` is the "
              "demonstrator on the same test positions (what the metric can reach).", ""]
    return "\n".join(lines)


def report_split(report: dict[str, Any], world: str) -> str:
    return next((r["split"] for r in report["results"] if r["world"] == world), "")


def _fmt(values: dict[str, list[float]], method: str, idx: list[int]) -> str:
    v = values.get(method)
    return "—" if v is None else f"{np.mean([v[i] for i in idx]):.3f}"


def _se(values: dict[str, list[float]], method: str) -> str:
    """Standard error of a method's mean over its episodes (sample sd / sqrt(n))."""
    v = values.get(method)
    return "—" if v is None else f"{np.std(v, ddof=1) / np.sqrt(len(v)):.3f}"


def _plots(folder: Path, report: dict[str, Any], histories: Sequence[dict[str, Any]], methods: Sequence[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    rows = [r for h in histories for r in h["rows"]]
    x = np.arange(1, len(rows) + 1)
    ax.plot(x, [r["train_loss"] for r in rows], label="train")
    ax.plot(x, [r["val_loss"] for r in rows], label="validation")
    for h in histories[1:]:
        start = sum(len(g["rows"]) for g in histories[: histories.index(h)])
        ax.axvline(start + 0.5, color="grey", lw=0.6, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("epoch (dotted: DAgger round)")
    ax.set_ylabel("action squared error")
    ax.legend()
    fig.tight_layout()
    _save(fig, folder / "training_loss.png")
    plt.close(fig)

    worlds = list(dict.fromkeys(r["world"] for r in report["results"]))
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(worlds)), 3.8))
    width = 0.8 / len(methods)
    for j, m in enumerate(methods):
        vals = [next((r["value"] for r in report["results"] if r["world"] == w and r["method"] == m), np.nan)
                for w in worlds]
        ax.bar(np.arange(len(worlds)) + j * width, vals, width, label=m)
    ax.set_xticks(np.arange(len(worlds)) + 0.4 - width / 2)
    ax.set_xticklabels([w + (" *" if report_split(report, w) == "holdout" else "") for w in worlds],
                       rotation=45, ha="right", fontsize=8)
    ax.set_ylabel(report["results"][0]["metric"] if report["results"] else "")
    ax.set_title("evaluation (* held out)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, folder / "evaluation.png")
    plt.close(fig)


def _save(fig: Any, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    files.write_bytes(path, buf.getvalue())


def command_line() -> str:
    return " ".join(Path(sys.argv[0]).name if i == 0 else a for i, a in enumerate(sys.argv))
