"""`compodsl run`: the Chapter 3 pipeline with resumable stages.

Takes a spec, a backend, a budget and a seed; compiles the spec, then runs
the stages in order, each recorded in `OUT/state.json` when it completes:

    collect:0  train:0  collect:1  train:1  ...  evaluate  render  [ppo:NAME ...]  report

(`collect:r` for r >= 1 are DAgger rounds rolled out with the policy of
`train:r-1`; `render` draws the held-out worlds' final frames, Fig 3.9;
`ppo:NAME` fine-tunes per PPO train block, Fig 3.7). Every artefact is written atomically; training checkpoints
each epoch. `resume=True` skips completed stages and continues an
interrupted training round from its last epoch, so the report equals an
uninterrupted run of the same seed (tests/runtime check both that and
determinism).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from compodsl import checkpoint as ckpt
from compodsl import ir
from compodsl.errors import CompoError, Diagnostic, warn
from compodsl.runtime import files, frames, report
from compodsl.runtime.collect import Executor, LocalExecutor, Setup, collect, jobs_for, merge
from compodsl.runtime.evaluate import EvalJob, evaluate_world
from compodsl.runtime.frames import FrameJob, final_frames
from compodsl.runtime.memory import keep_freed_memory
from compodsl.runtime.plan import FinetunePlan, RunPlan, finetune_plans, is_finetune, is_task_sequence, make_plan
from compodsl.runtime.train import Interrupted, TrainConfig, resolve_precision, train_round, world_data

STATE = "state.json"
# Write failures that are the machine's, not the spec's or compodsl's: a full disk, a
# quota, a read-only or forbidden folder. A run stopped by one continues with --resume.
UNWRITABLE = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM})
OWNED = ("data", "train", "ppo", "checkpoints", "plots", "eval", STATE, "report.json", "report.md", "metrics.csv",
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
    threads: int = 1  # torch threads of training and evaluation (more only pays on an otherwise idle machine)
    progress: bool = True  # rich progress bars on stderr
    log: bool = False  # without bars: a plain line per stage on stderr (and one a minute in long ones)
    stop_after: str | None = None  # tests: raise Interrupted after this stage ("collect:1", "train:0@2")


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError


def default_workers(opts: RunOptions) -> int:
    """`--workers`, where 0 means one process per CPU at the full budget and inline at quick."""
    return opts.workers or ((os.cpu_count() or 1) if opts.budget == "full" else 1)


def default_out(opts: RunOptions) -> Path:
    return Path("runs") / Path(opts.spec).stem / f"{opts.backend}-{opts.budget}-seed{opts.seed}"


class Progress:
    """rich progress bars on stderr (a terminal), plain lines on stderr (`log`: a log
    file, CI, a pipe), or nothing (tests)."""

    LOG_EVERY = 60.0  # seconds between a long stage's progress lines in a log

    def __init__(self, enabled: bool, log: bool = False) -> None:
        self.bar: Any = None
        self.log = log and not enabled
        self._line: _Line | None = None  # the log's stage in progress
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
        self._end_line()
        if self.bar is not None:
            self.bar.__exit__(None, None, None)

    def task(self, description: str, total: int, log: bool = True, alone: bool = True) -> Callable[[int, str], None]:
        """A bar; call what it returns to advance it (with a note beside it). In a log,
        the stage's lines (none where `log` is false: per-world bars that `collapse` sums up);
        a stage `alone` ends the one before it, one that is not runs beside the others
        (seeds trained side by side)."""
        if self.bar is not None:
            return _Bar(self.bar, self.bar.add_task(description, total=total, note=""))
        if not self.log or not log:
            return _nothing
        if not alone:
            return _Line(description, total, self.LOG_EVERY)
        self._end_line()
        self._line = _Line(description, total, self.LOG_EVERY)
        return self._line

    def collapse(self, ticks: Iterable[Callable[[int, str], None]], line: str) -> None:
        """Replace finished bars by one printed line: a bar per world and round would
        otherwise pile up (72 bars by the end of reach_positions' six rounds)."""
        if self.bar is None:
            if self.log:
                self._end_line()
                _say(line)
            return
        for tick in ticks:
            if isinstance(tick, _Bar):
                self.bar.remove_task(tick.task_id)
        self.bar.console.print(line)

    def _end_line(self) -> None:
        """End the log's stage in progress: one that stops early, as training may, never reaches its total."""
        if self._line is not None:
            self._line.close()
            self._line = None


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class _Line:
    """One stage in a log: a line when it ends, and one every `every` seconds while it runs."""

    def __init__(self, description: str, total: int, every: float) -> None:
        self.description, self.total, self.every = description, total, every
        self.done, self.note = 0, ""
        self.start = self.last = time.perf_counter()
        self.closed = False

    def __call__(self, n: int, note: str = "") -> None:
        self.done += n
        self.note = note or self.note
        now = time.perf_counter()
        if self.done >= self.total:
            self.close()
        elif now - self.last >= self.every:
            self.last = now
            _say(self._text(now))

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            _say(self._text(time.perf_counter()))

    def _text(self, now: float) -> str:
        return (f"{self.description}: {self.done}/{self.total} in {now - self.start:.0f} s"
                + (f", {self.note}" if self.note else ""))


@dataclass(frozen=True)
class _Bar:
    """One rich progress bar (`task_id` in `bars`); calling it advances the bar."""

    bars: Any
    task_id: Any

    def __call__(self, n: int, note: str = "") -> None:
        self.bars.update(self.task_id, advance=n, note=note)


def _nothing(n: int, note: str = "") -> None:
    return None


def run(opts: RunOptions, executor: Executor | None = None) -> dict[str, Any]:
    """Run (or resume) the pipeline; returns the report (also in OUT/report.json)."""
    import torch

    threads = torch.get_num_threads()
    # One thread by default: the networks are small and these CPUs are shared;
    # more threads beside another busy process oversubscribe them (measured 30x
    # slower per state-bank step, 10x per image step). On an idle machine the
    # image step gains from two (0.24 -> 0.14 s, bench/image_step.py).
    torch.set_num_threads(max(1, opts.threads))
    # a training step's freed tensors stay in the heap for the next step instead of being
    # faulted in again as fresh pages: 1.2x per reach_colors step (compodsl.runtime.memory)
    keep_freed_memory()
    try:
        return _run(opts, executor)
    except OSError as e:
        if e.errno not in UNWRITABLE:
            raise
        where = f" ({e.filename})" if e.filename else ""
        raise CompoError(Diagnostic("E628", f"cannot write the run folder {opts.out or default_out(opts)}: "
                                    f"{e.strerror}{where}", None,
                                    "every completed stage is kept: free space (or fix the folder's permissions) "
                                    "and run the same command again with --resume")) from None
    finally:
        torch.set_num_threads(threads)


def _run(opts: RunOptions, executor: Executor | None) -> dict[str, Any]:
    t_start = time.perf_counter()
    import compodsl

    program = compodsl.compile(opts.spec, seed=opts.seed)
    if is_task_sequence(program.spec):  # task sequences (Chapter 6) have their own stages
        from compodsl.runtime import sequence_run

        return sequence_run.run(opts, program)
    plan = make_plan(program, opts.budget)
    for w in plan.warnings:
        warn(w)
    if plan.train.worlds != "train":
        raise CompoError(Diagnostic("E620", f"`worlds = {plan.train.worlds}` in a train block is not run by "
                                    "`compodsl run` yet", None, "train the universe's training split"))
    workers = default_workers(opts)
    pool = executor or LocalExecutor(workers)
    try:
        with Progress(opts.progress, opts.log) as bars:
            pipeline = Pipeline(opts, program, plan, pool, bars, workers)
            pipeline.wall["compile"] = time.perf_counter() - t_start
            for r in range(plan.rounds):
                pipeline.stage(f"collect:{r}", "collection", partial(pipeline.collect_round, r))
                pipeline.stage(f"train:{r}", "training", partial(pipeline.train_round, r))
            pipeline.stage("evaluate", "evaluation", pipeline.evaluate)
            pipeline.stage("render", "rendering", pipeline.render_frames)
            for ft in pipeline.finetunes:
                pipeline.stage(f"ppo:{ft.name}", "finetuning", partial(pipeline.finetune, ft))
            return pipeline.write_report()
    finally:
        if executor is None:
            pool.close()


class Stages:
    """What the run pipelines share (this one and `sequence_run`'s): each stage runs
    once, is timed under its kind and is recorded in `state.json` when it completes."""

    opts: RunOptions
    out: Path
    state: dict[str, Any]
    wall: dict[str, float]

    def stage(self, name: str, kind: str, body: Callable[[], None]) -> None:
        """Run `body` unless a resumed run already completed it; record it and its time."""
        if name in self.state["done"]:
            return
        t0 = time.perf_counter()
        body()
        self.wall[kind] = self.wall.get(kind, 0.0) + time.perf_counter() - t0
        self.state["done"].append(name)
        files.write_json(self.out / STATE, self.state)
        if self.opts.stop_after == name:
            raise Interrupted(f"stopped after stage {name}")


class Pipeline(Stages):
    """The stages of one run folder; each stage runs once and is recorded in `state.json`."""

    def __init__(self, opts: RunOptions, program: Any, plan: RunPlan, pool: Executor, bars: Progress,
                 workers: int) -> None:
        self.opts, self.program, self.plan, self.pool, self.bars, self.workers = opts, program, plan, pool, bars, workers
        self.out = Path(opts.out or default_out(opts))
        self.identity = {"spec": str(opts.spec), "spec_sha256": program.spec_sha256, "backend": opts.backend,
                         "seed": opts.seed, "budget": opts.budget, "versions": report.versions()}
        self.precision = resolve_precision(plan.train.precision)  # once: `auto` resolved on this machine
        self.state = open_state(self.out, self.identity, opts.resume, self.precision)
        self.wall: dict[str, float] = self.state.setdefault("wall", {})
        self.histories: list[dict[str, Any]] = self.state.setdefault("histories", [])
        self.setup = Setup(str(Path(opts.spec)), program.universe.name, opts.backend)
        self.train_worlds = [w.name for w in program.train_worlds()]
        self.experts = {w.name: plan.expert_for(program, w).as_job() for w in program.worlds}
        self.methods = ["composed", *(b.label for b in plan.baselines)]
        self.bank = program.new_bank(opts.seed)
        supervised = next((b.name for b in program.spec.of_kind(ir.Train) if not is_finetune(b)), None)
        self.finetunes = finetune_plans(program, opts.budget, supervised)

    def round_dir(self, r: int) -> Path:
        return self.out / "train" / f"round{r}"

    def data_file(self, r: int, world: str) -> Path:
        return self.out / "data" / f"round{r}" / f"{world.replace('/', '__')}.npz"

    def collect_round(self, r: int) -> None:
        """Round 0: the expert with noise; round r: the policy of round r-1, relabelled by the expert."""
        plan = self.plan
        policy = str(self.round_dir(r - 1) / "final") if r > 0 else None
        jobs = jobs_for(self.setup, self.train_worlds, r, plan.train.demos, self.opts.seed, plan.noise, self.experts,
                        policy, chunk=max(1, plan.train.demos // 4))
        label = f"{'expert' if r == 0 else 'DAgger'} {r}"
        ticks = {w: self.bars.task(f"{label} {w}", plan.train.demos, log=False) for w in self.train_worlds}
        t0 = time.perf_counter()
        parts = self.pool.map(collect, jobs, partial(_tick_job, jobs, ticks))
        self.bars.collapse(ticks.values(), f"{label}: {len(self.train_worlds)} worlds x {plan.train.demos} "
                                           f"episodes collected in {time.perf_counter() - t0:.1f} s")
        for w in self.train_worlds:
            merged = merge([p for j, p in zip(jobs, parts, strict=True) if j.world == w])
            merged["episode"] = merged["episode"] + r * 1_000_000  # episode ids unique across rounds
            files.write_arrays(self.data_file(r, w), merged)
        if r == 0:
            self.check_space(sum(self.data_file(0, w).stat().st_size for w in self.train_worlds))

    def check_space(self, round_bytes: int) -> None:
        """Every DAgger round writes about what round 0 did: warn now if the disk cannot
        hold them all, rather than stop for space an hour into the run."""
        rounds = self.plan.rounds - 1
        need, free = round_bytes * rounds, shutil.disk_usage(self.out).free
        if need > free:
            warn(Diagnostic(
                "W628", f"round 0's data took {_size(round_bytes)} of {self.out / 'data'}; the {rounds} DAgger rounds "
                f"to come need about {_size(need)} more, and {_size(free)} is free there", None,
                "free space or pass another --out; a run stopped by a full disk continues with --resume",
                severity="warning"))

    def train_round(self, r: int) -> None:
        """Train on the data of rounds 0..r, warm-started from round r-1 (resumes mid-round)."""
        plan, opts = self.plan, self.opts
        if r > 0:
            ckpt.load(self.bank, self.round_dir(r - 1) / "final")
        data = {w: world_data(merge([files.read_arrays(self.data_file(k, w)) for k in range(r + 1)]),
                              plan.validation, opts.seed, w) for w in self.train_worlds}
        cfg = TrainConfig(opts.seed, r, plan.epochs_per_round, plan.train.batch, plan.lr, plan.weight_decay,
                          plan.betas, plan.patience, plan.updates_per_round, self.precision)
        rows = sum(len(d.train_rows) for d in data.values())
        tick = self.bars.task(f"train round {r} ({rows} rows)", cfg.epochs_for(data))
        stop = None
        if opts.stop_after and opts.stop_after.startswith(f"train:{r}@"):
            stop = int(opts.stop_after.partition("@")[2])
        hist = train_round(self.program, self.bank, data, cfg, self.round_dir(r), partial(_tick_epoch, tick), stop)
        files.write_folder(self.round_dir(r) / "final", lambda tmp: ckpt.save(self.bank, self.program, tmp))
        self.histories.append({"round": r, "rows": hist.rows, "best_epoch": hist.best_epoch})

    def finetune(self, ft: FinetunePlan) -> None:
        """PPO on the block's world from its initialisation (resumes from the block's last update)."""
        from compodsl.runtime.ppo import FinetuneJob, finetune, horizon_of, sizes

        stop = None
        if self.opts.stop_after and self.opts.stop_after.startswith(f"ppo:{ft.name}@"):
            stop = int(self.opts.stop_after.partition("@")[2])
        job = FinetuneJob(ft, self.program, self.opts.backend, self.opts.seed,
                          self.final if ft.init in ("composed", "wrong") else None,
                          self.out / "ppo" / ft.name.replace("/", "__"), stop)
        horizon = horizon_of(self.program, self.program.world(ft.worlds[0]))
        tick = self.bars.task(f"PPO {ft.name}", sizes(ft, horizon)[1])
        finetune(job, lambda row: tick(1, f"task distance {row['cost']:.3f}"))

    @property
    def final(self) -> Path:
        return self.round_dir(self.plan.rounds - 1) / "final"

    def eval_jobs(self) -> list[EvalJob]:
        plan, ev = self.plan, self.plan.evaluate
        methods = (("composed", "composed", None, None),
                   *((b.label, b.kind, b.dov, b.value) for b in plan.baselines),
                   ("expert", "expert", None, None))
        return [EvalJob(self.setup, w, str(self.final), self.opts.seed + 1, methods, tuple(ev.seeds), ev.positions,
                        ev.episodes, plan.metric_last, self.experts[w], plan.metric)
                for w in _eval_worlds(self.program, ev)]

    def evaluate(self) -> None:
        jobs = self.eval_jobs()
        tick = self.bars.task("evaluate worlds", len(jobs))
        results = self.pool.map(evaluate_world, jobs, partial(_tick_world, jobs, tick))
        files.write_json(self.out / "eval" / "results.json", results)

    def render_frames(self) -> None:
        """Fig 3.9: the last frame of every test position's episode, per method, for each held-out world."""
        positions = tuple(range(self.plan.evaluate.positions))
        jobs = [FrameJob(job, positions) for job in self.eval_jobs()
                if self.program.split(self.program.world(job.world)) == "holdout"]
        if not jobs:
            return
        tick = self.bars.task("render final frames", len(jobs))
        try:
            results = self.pool.map(final_frames, jobs, partial(_tick_world, [j.eval for j in jobs], tick))
        except Exception as e:  # noqa: BLE001 - frames are an illustration; a machine without GL still gets its numbers
            print(f"warning: final frames not rendered ({type(e).__name__}: {e}); "
                  f"MuJoCo rendered with MUJOCO_GL={os.environ.get('MUJOCO_GL', '(unset)')}; headless it needs egl or osmesa",
                  file=sys.stderr)
            return
        frames.write_frames(self.out, results, positions)

    def write_report(self) -> dict[str, Any]:
        program, plan, out, wall = self.program, self.plan, self.out, self.wall
        t0 = time.perf_counter()
        evaluations = json.loads((out / "eval" / "results.json").read_text())
        splits = {w.name: program.split(w) for w in program.worlds}
        files.write_folder(out / "checkpoints", lambda tmp: ckpt.save(bank_of(program, self.final), program, tmp))
        manifest = {"identity": self.identity, "spec_files_sha256": report.file_hashes(program.spec),
                    "seeds": {"run": self.opts.seed, "random_baseline": self.opts.seed + 1,
                              "evaluate": list(plan.evaluate.seeds)},
                    "plan": {"rounds": plan.rounds, "epochs_per_round": plan.epochs_per_round,
                             "demos": plan.train.demos, "batch": plan.train.batch, "noise": plan.noise,
                             "lr": plan.lr, "weight_decay": plan.weight_decay, "validation": plan.validation,
                             "patience": plan.patience, "updates": plan.train.updates,
                             "updates_per_round": plan.updates_per_round, "workers": self.workers,
                             "threads": self.opts.threads, "precision": self.precision},
                    "command": report.command_line(), "stages": self.state["done"]}
        metric = report.metric_name(plan.metric, plan.metric_last)
        wall["report"] = 0.0
        rep = report.build_report(self.identity, splits, evaluations, metric, self.methods, _totals(wall))
        if self.finetunes:
            curves = {ft.name: json.loads((self.out / "ppo" / ft.name.replace("/", "__") / "curve.json").read_text())
                      for ft in self.finetunes}
            rep["learning_curves"] = report.learning_curves(self.finetunes, curves)
        if plan.conditions:  # the test positions are the training layouts (report.md says so)
            rep["conditions"] = plan.conditions
        report.write_all(out, rep, evaluations, self.histories, manifest, program.universe.name, self.methods)
        wall["report"] = time.perf_counter() - t0
        rep["wall_time_s"] = {k: round(v, 3) for k, v in _totals(wall).items()}
        if (out / "plots" / "final_frames.png").exists():
            rep["final_frames"] = "plots/final_frames.png"
        files.write_json(out / "report.json", rep)
        files.write_text(out / "report.md", report.markdown(rep, evaluations, program.universe.name, self.methods))
        if "report" not in self.state["done"]:
            self.state["done"].append("report")
        files.write_json(out / STATE, self.state)
        return rep


def _totals(wall: dict[str, float]) -> dict[str, float]:
    return {**{k: v for k, v in wall.items() if k != "total"},
            "total": sum(v for k, v in wall.items() if k != "total")}


def _tick_world(jobs: list[Any], tick: Callable[[int, str], None], i: int, _result: object) -> None:
    tick(1, jobs[i].world)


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


def open_state(out: Path, identity: dict[str, Any], resume: bool, precision: str) -> dict[str, Any]:
    """The run's state: resumed when asked and compatible, else a fresh folder. Compatible:
    the same identity, and the same training precision (`auto` resolves per machine, and a run
    resumed in another precision would not end with the uninterrupted run's report)."""
    key = {k: v for k, v in identity.items() if k != "versions"} | {"precision": precision}
    path = out / STATE
    if resume and path.exists():
        state: dict[str, Any] = json.loads(path.read_text())
        saved = {"precision": precision} | state.get("identity", {})  # folders from before the key: compatible
        diff = [k for k in key if saved.get(k) != key[k]]
        if diff == ["precision"]:
            raise CompoError(Diagnostic("E627", f"{out} holds a run trained in {saved['precision']}, and this machine "
                                        f"trains the spec in {precision}; it cannot be resumed here", None,
                                        "resume it on a machine with the same bf16 support (AMX or AVX-512 BF16), "
                                        "or start it again with another --out"))
        if diff:
            raise CompoError(Diagnostic("E627", f"{out} holds a run with another {', '.join(diff)}; it cannot be "
                                        "resumed with these options", None,
                                        "pass the same spec, backend, budget and seed, or another --out"))
        state["identity"] = key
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
