"""`compodsl run`: the Chapter 3 pipeline with resumable stages.

Takes a spec, a backend, a budget and a seed; compiles the spec, then runs
the stages in order, each recorded in `OUT/state.json` when it completes:

    collect:0  train:0  collect:1  train:1  ...  evaluate  report

(`collect:r` for r >= 1 are DAgger rounds rolled out with the policy of
`train:r-1`). Every artefact is written atomically; training checkpoints
each epoch. `resume=True` skips completed stages and continues an
interrupted training round from its last epoch, so the report equals an
uninterrupted run of the same seed (tests/runtime check both that and
determinism).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from compodsl import checkpoint as ckpt
from compodsl.errors import CompoError, Diagnostic
from compodsl.runtime import files, report
from compodsl.runtime.collect import Executor, LocalExecutor, Setup, collect, jobs_for, merge
from compodsl.runtime.evaluate import EvalJob, evaluate_world
from compodsl.runtime.plan import make_plan
from compodsl.runtime.train import Interrupted, TrainConfig, train_round, world_data

STATE = "state.json"
OWNED = ("data", "train", "checkpoints", "plots", "eval", STATE, "report.json", "report.md", "metrics.csv",
         "manifest.json")


@dataclass
class RunOptions:
    spec: Path
    backend: str = "mujoco"
    budget: str = "quick"
    seed: int = 0
    out: Path | None = None
    resume: bool = False
    workers: int = 1  # collection/evaluation processes; 0: one per CPU for `full`, inline for `quick`
    progress: bool = True
    stop_after: str | None = None  # tests: raise Interrupted after this stage ("collect:1", "train:0@2")


def default_out(opts: RunOptions) -> Path:
    return Path("runs") / Path(opts.spec).stem / f"{opts.backend}-{opts.budget}-seed{opts.seed}"


class Progress:
    """rich progress bars on stderr, or nothing (tests, pipes)."""

    def __init__(self, enabled: bool) -> None:
        self.bar: Any = None
        if enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as Bars

            self.bar = Bars(TextColumn("{task.description:<28}"), BarColumn(), MofNCompleteColumn(),
                            TimeElapsedColumn(), TextColumn("{task.fields[note]}"),
                            console=Console(stderr=True), transient=False)

    def __enter__(self) -> Progress:
        if self.bar is not None:
            self.bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.__exit__(None, None, None)

    def task(self, description: str, total: int) -> Callable[[int, str], None]:
        bar = self.bar
        if bar is None:
            return _nothing
        tid = bar.add_task(description, total=total, note="")

        def tick(n: int, note: str = "") -> None:
            bar.update(tid, advance=n, note=note)

        return tick


def _nothing(n: int, note: str = "") -> None:
    return None


def run(opts: RunOptions, executor: Executor | None = None) -> dict[str, Any]:
    """Run (or resume) the pipeline; returns the report (also in OUT/report.json)."""
    import torch

    threads = torch.get_num_threads()
    # One thread: the networks are small and these CPUs are shared; more
    # threads oversubscribe them (measured 30x slower per training step).
    torch.set_num_threads(1)
    try:
        return _run(opts, executor)
    finally:
        torch.set_num_threads(threads)


def _run(opts: RunOptions, executor: Executor | None) -> dict[str, Any]:
    t_start = time.perf_counter()
    out = Path(opts.out or default_out(opts))
    import compodsl

    program = compodsl.compile(opts.spec, seed=opts.seed)
    plan = make_plan(program, opts.budget)
    identity = {"spec": str(opts.spec), "spec_sha256": program.spec_sha256, "backend": opts.backend,
                "seed": opts.seed, "budget": opts.budget, "versions": report.versions()}
    state = _open_state(out, identity, opts.resume)
    wall: dict[str, float] = state.setdefault("wall", {})
    wall["compile"] = time.perf_counter() - t_start
    setup = Setup(str(Path(opts.spec)), program.universe.name, opts.backend)
    train_worlds = [w.name for w in program.train_worlds()]
    if plan.train.worlds != "train":
        raise CompoError(Diagnostic("E620", f"`worlds = {plan.train.worlds}` in a train block is not run by "
                                    "`compodsl run` yet", None, "train the universe's training split"))
    all_worlds = [w.name for w in program.worlds]
    experts = {w: plan.expert_for(program, program.world(w)).as_job() for w in all_worlds}
    workers = opts.workers or ((os.cpu_count() or 1) if opts.budget == "full" else 1)
    pool = executor or LocalExecutor(workers)

    @contextmanager
    def stage(name: str, kind: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        wall[kind] = wall.get(kind, 0.0) + time.perf_counter() - t0
        state["done"].append(name)
        files.write_json(out / STATE, state)
        if opts.stop_after == name:
            raise Interrupted(f"stopped after stage {name}")

    histories: list[dict[str, Any]] = state.setdefault("histories", [])
    bank = program.new_bank(opts.seed)
    try:
        with Progress(opts.progress) as bars:
            for r in range(plan.rounds):
                data_dir = out / "data" / f"round{r}"
                if f"collect:{r}" not in state["done"]:
                    with stage(f"collect:{r}", "collection"):
                        policy = str(out / "train" / f"round{r - 1}" / "final") if r > 0 else None
                        jobs = jobs_for(setup, train_worlds, r, plan.train.demos, opts.seed, plan.noise, experts,
                                        policy, chunk=max(1, plan.train.demos // 4))
                        ticks = {w: bars.task(f"{'expert' if r == 0 else 'DAgger'} {r} {w}", plan.train.demos)
                                 for w in train_worlds}
                        parts = pool.map(collect, jobs, partial(_tick_job, jobs, ticks))
                        for w in train_worlds:
                            merged = merge([p for j, p in zip(jobs, parts, strict=True) if j.world == w])
                            merged["episode"] = merged["episode"] + r * 1_000_000
                            files.write_arrays(data_dir / f"{_slug(w)}.npz", merged)
                round_dir = out / "train" / f"round{r}"
                if f"train:{r}" not in state["done"]:
                    with stage(f"train:{r}", "training"):
                        if r > 0:
                            ckpt.load(bank, out / "train" / f"round{r - 1}" / "final")
                        data = {w: world_data(merge([files.read_arrays(out / "data" / f"round{k}" / f"{_slug(w)}.npz")
                                                     for k in range(r + 1)]), plan.validation, opts.seed, w)
                                for w in train_worlds}
                        cfg = TrainConfig(opts.seed, r, plan.epochs_per_round, plan.train.batch, plan.lr,
                                          plan.weight_decay, plan.betas, plan.patience)
                        tick = bars.task(f"train round {r} ({sum(len(d.train_rows) for d in data.values())} rows)",
                                         cfg.epochs)
                        stop = None
                        if opts.stop_after and opts.stop_after.startswith(f"train:{r}@"):
                            stop = int(opts.stop_after.partition("@")[2])
                        hist = train_round(program, bank, data, cfg, round_dir,
                                           partial(_tick_epoch, tick),
                                           stop)
                        files.write_folder(round_dir / "final", lambda tmp: ckpt.save(bank, program, tmp))
                        histories.append({"round": r, "rows": hist.rows, "best_epoch": hist.best_epoch})
            final = out / "train" / f"round{plan.rounds - 1}" / "final"
            methods = ["composed", *(b.label for b in plan.baselines)]
            if "evaluate" not in state["done"]:
                with stage("evaluate", "evaluation"):
                    ev = plan.evaluate
                    mlist = (("composed", "composed", None, None),
                             *((b.label, b.kind, b.dov, b.value) for b in plan.baselines),
                             ("expert", "expert", None, None))
                    jobs_e = [EvalJob(setup, w, str(final), opts.seed + 1, mlist, tuple(ev.seeds), ev.positions,
                                      ev.episodes, plan.metric_last, experts[w]) for w in _eval_worlds(program, ev)]
                    tick = bars.task("evaluate worlds", len(jobs_e))
                    results = pool.map(evaluate_world, jobs_e, lambda i, _res: tick(1, jobs_e[i].world))
                    files.write_json(out / "eval" / "results.json", results)
            evaluations = json.loads((out / "eval" / "results.json").read_text())
            t_rep = time.perf_counter()
            splits = {w.name: program.split(w) for w in program.worlds}
            wall["report"] = 0.0
            wall["total"] = sum(v for k, v in wall.items() if k != "total")
            rep = report.build_report(identity, splits, evaluations, report.metric_name(plan.metric, plan.metric_last),
                                      methods, wall)
            files.write_folder(out / "checkpoints", lambda tmp: ckpt.save(bank_of(program, final), program, tmp))
            manifest = {"identity": identity, "spec_files_sha256": report.file_hashes(program.spec),
                        "seeds": {"run": opts.seed, "random_baseline": opts.seed + 1,
                                  "evaluate": list(plan.evaluate.seeds)},
                        "plan": {"rounds": plan.rounds, "epochs_per_round": plan.epochs_per_round,
                                 "demos": plan.train.demos, "batch": plan.train.batch, "noise": plan.noise,
                                 "lr": plan.lr, "weight_decay": plan.weight_decay, "validation": plan.validation,
                                 "patience": plan.patience, "workers": workers},
                        "command": report.command_line(), "stages": state["done"]}
            report.write_all(out, rep, evaluations, histories, manifest, program.universe.name, methods)
            wall["report"] = time.perf_counter() - t_rep
            wall["total"] = sum(v for k, v in wall.items() if k != "total")
            rep["wall_time_s"] = {k: round(v, 3) for k, v in wall.items()}
            files.write_json(out / "report.json", rep)
            if "report" not in state["done"]:
                state["done"].append("report")
            files.write_json(out / STATE, state)
            return rep
    finally:
        if executor is None:
            pool.close()


def _tick_job(jobs: list[Any], ticks: dict[str, Callable[[int, str], None]], i: int, _result: object) -> None:
    ticks[jobs[i].world](len(jobs[i].episodes), "")


def _tick_epoch(tick: Callable[[int, str], None], row: dict[str, float]) -> None:
    tick(1, f"loss {row['train_loss']:.4f} val {row['val_loss']:.4f}")


def bank_of(program: Any, folder: Path) -> Any:
    bank = program.new_bank(0)
    ckpt.load(bank, folder)
    return bank


def _eval_worlds(program: Any, ev: Any) -> list[str]:
    if ev.worlds == "all":
        return [w.name for w in program.worlds]
    if isinstance(ev.worlds, list):
        return [program.world(w).name for w in ev.worlds]
    return [w.name for w in program.worlds.split(ev.worlds)]


def _slug(world: str) -> str:
    return world.replace("/", "__")


def _open_state(out: Path, identity: dict[str, Any], resume: bool) -> dict[str, Any]:
    """The run's state: resumed when asked and compatible, else a fresh folder."""
    key = {k: v for k, v in identity.items() if k != "versions"}
    path = out / STATE
    if resume and path.exists():
        state: dict[str, Any] = json.loads(path.read_text())
        if state.get("identity") != key:
            diff = [k for k in key if state.get("identity", {}).get(k) != key[k]]
            raise CompoError(Diagnostic("E621", f"{out} holds a run with another {', '.join(diff)}; it cannot be "
                                        "resumed with these options", None,
                                        "pass the same spec, backend, budget and seed, or another --out"))
        state["done"] = [s for s in state["done"] if s != "report"]
        return state
    for name in OWNED:  # a fresh run replaces only what a run writes
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    state = {"identity": key, "done": [], "wall": {}, "histories": []}
    files.write_json(path, state)
    return state
