"""`compodsl run` for task-sequence specs: Chapter 6's plan vectors on the crafting world.

Takes the run options and a compiled crafting spec (a `train` block with a
`grid_planner` expert and `sequence` / `compose` evaluation cases, e.g.
`specs/cpv/crafting*.compo`); runs these stages, each recorded in
`OUT/state.json` when it completes:

    data  train:0  evaluate:0  train:1  evaluate:1  ...  report

(with several workers, each seed's `train:k` and `evaluate:k` run in a
worker process of their own, side by side: `SeedWork`, `run_side_by_side`)

- `data`: the paired demonstrations (`compodsl.datasets`, cached under `OUT/data`,
  or under `$COMPODSL_DATASETS`, shared by runs of the same world);
- `train:k`: one model per evaluation seed (its own initial weights and batch
  order), checkpointed with its optimiser and sampler every tenth of its steps
  under `OUT/train/seedS/`, so `--resume` continues mid-training exactly;
- `evaluate:k`: Table 6.1 per case: the trained policy, the same network
  untrained (`random`) and the planner told the tasks (`expert`, a reference
  row) on the same episodes, written to `OUT/eval/seedS.json`;
- `report`: `report.json` (DESIGN.md rows: `world` = the case, `value` = mean
  success % over seeds, with `std` and per-seed values), `report.md` (our
  table beside the thesis' Table 6.1), `metrics.csv` (one row per episode),
  `checkpoints/seedS/*.safetensors`, `manifest.json`.

Seeds: training seed `1000 * run seed + s`, evaluation episodes from seed
`10_000 + s`, so every variant (CPV, TE, Naive) meets the same test episodes.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import pickle
import shutil
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from queue import Empty
from typing import Any

import numpy as np
import torch
from compodsl_grid import GridModel, compile_world
from safetensors.torch import load_file, save_file

from compodsl import checkpoint as ckpt
from compodsl import cpv, ir
from compodsl.datasets import PairedDataset, load_or_build
from compodsl.errors import CompoError, Diagnostic
from compodsl.evaluate import settings_model
from compodsl.program import compile as compile_spec
from compodsl.runtime import files, report
from compodsl.runtime.collect import exit_with_parent_thread
from compodsl.runtime.run import STATE, Progress, RunOptions, Stages, default_out, default_workers, open_state
from compodsl.runtime.train import Interrupted, resolve_precision
from compodsl.sequences import CompositionSetting, EvalSetting, TaskProgram
from compodsl.vocabulary.blocks import EvaluateSettings, TrainSettings

METRIC = "success_percent"
CHECKPOINTS_PER_RUN = 10
BACKEND = "grid"
#: A dataset cache shared by runs (default: the run folder's `data/`); the
#: key is the world, so the variants under specs/cpv/ share one dataset.
DATASETS_ENV = "COMPODSL_DATASETS"

#: Table 6.1 (success %, mean, std over 3 seeds; thesis §6.5), by model.
#: "CPV-Plain" is the row the table prints as "CPV-Naive" (imitation only).
THESIS_6_1: dict[str, list[tuple[float, float]]] = {
    "Naive": [(29, 2), (9, 2), (7, 2), (29, 10), (24, 5), (5, 2)],
    "TECNet": [(49, 11), (17, 7), (7, 6), (59, 11), (43, 11), (29, 23)],
    "TE": [(53, 4), (28, 2), (25, 20), (32, 1), (44, 25), (18, 12)],
    "TE-Pair": [(64, 1), (31, 1), (18, 2), (55, 3), (53, 8), (21, 2)],
    "TE-Hom": [(50, 4), (27, 2), (21, 1), (51, 1), (52, 1), (20, 1)],
    "TE-Full": [(61, 8), (28, 8), (13, 2), (60, 1), (47, 7), (23, 7)],
    "CPV-Plain": [(51, 8), (19, 5), (9, 2), (31, 16), (30, 15), (5, 2)],
    "CPV-Pair": [(68, 11), (44, 14), (31, 13), (2, 3), (1, 2), (0, 0)],
    "CPV-Hom": [(63, 3), (35, 5), (27, 8), (71, 8), (60, 11), (26, 14)],
    "CPV-Full": [(73, 2), (40, 3), (28, 6), (76, 3), (64, 6), (30, 10)],
}
THESIS_CASES = ("four_skills", "eight_skills", "sixteen_skills", "one_plus_one", "two_two", "four_four")
THESIS_HEADERS = ("4 skills", "8 skills", "16 skills", "1+1", "2,2", "4,4")
#: Which Table 6.1 row a spec file reproduces (the variants under specs/cpv/).
VARIANT_ROWS = {"crafting": "CPV-Full", "crafting_hom": "CPV-Hom", "crafting_pair": "CPV-Pair",
                "crafting_plain": "CPV-Plain", "crafting_te": "TE", "crafting_tecnet": "TECNet",
                "crafting_naive": "Naive"}


@dataclass(frozen=True)
class SequencePlan:
    """Everything the stages read from the spec at one budget."""

    train: TrainSettings
    evaluate: EvaluateSettings
    tasks: TaskProgram
    settings: tuple[EvalSetting, ...]
    episodes: dict[str, int]  # per case
    peak: float
    precision: str  # of the training forward, `auto` resolved on this machine ("fp32" or "bf16")


def make_plan(program: Any, budget: str, precision: str | None = None) -> SequencePlan:
    """Read and check, before any data is built, what the run needs from the spec.
    `precision`: the parent's resolved one, for a seed's worker (not resolved, nor
    warned of, again)."""
    spec = program.spec
    tasks = TaskProgram.from_spec(spec)
    if tasks.expert is None:
        raise CompoError(Diagnostic("E645", "a task-sequence run needs an expert to demonstrate its tasks", spec.span,
                                    "add `expert = grid_planner(noise = 0.1)` and `tasks = <family>` to the train "
                                    "block"))
    if not tasks.settings:
        raise CompoError(Diagnostic("E646", "the spec has no `sequence` or `compose` evaluation case", spec.span,
                                    "add `case four_skills = sequence(<family>, horizon = 160)` to an evaluate block"))
    ev, capped = evaluate_settings(spec, budget)
    episodes = {s.name: min(s.episodes, ev.episodes) if capped else s.episodes for s in tasks.settings}
    train = cpv.train_settings(spec, budget)
    return SequencePlan(train, ev, tasks, tasks.settings, episodes, cpv.image_peak(spec),
                        precision or resolve_precision(train.precision))


def evaluate_settings(spec: ir.Spec, budget: str) -> tuple[EvaluateSettings, bool]:
    """The evaluate block at a budget, and whether it caps the cases' episodes
    (an `episodes` setting in the block or the budget)."""
    blocks = spec.of_kind(ir.Evaluate)
    block = blocks[0]
    settings = ir.at_budget(block, ir.budget_named(block, budget))  # a budget it does not name: its own
    ev = settings_model("evaluate", tuple(settings.values()), spec)
    assert isinstance(ev, EvaluateSettings)
    return ev, "episodes" in settings


def baselines(ev: EvaluateSettings) -> list[str]:
    """The evaluate block's baselines; a task-sequence run measures `random` (untrained weights)."""
    out = []
    for b in ev.baselines:
        name = getattr(b, "fn", str(b))
        if name != "random":
            raise CompoError(Diagnostic("E647", f"baseline `{name}` is not run for task sequences",
                                        getattr(b, "span", None), "supported: random"))
        out.append(name)
    return out


def run(opts: RunOptions, program: Any) -> dict[str, Any]:
    """Run (or resume) the task-sequence pipeline; returns the report (also in OUT/report.json)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small convolutions on shared cores: one thread is fastest
    try:
        with Progress(opts.progress, opts.log) as bars:
            return SequencePipeline(opts, program, bars).run()
    finally:
        torch.set_num_threads(threads)


class SequencePipeline(Stages):
    """The stages of one run folder."""

    def __init__(self, opts: RunOptions, program: Any, bars: Progress) -> None:
        self.opts, self.program, self.bars = opts, program, bars
        self.plan = make_plan(program, opts.budget)
        self.world = compile_world(program.spec)
        self.out = Path(opts.out or default_out(RunOptions(opts.spec, BACKEND, opts.budget, opts.seed)))
        self.identity = {"spec": str(opts.spec), "spec_sha256": program.spec_sha256, "backend": BACKEND,
                         "seed": opts.seed, "budget": opts.budget, "versions": report.versions()}
        self.state = open_state(self.out, self.identity, opts.resume, self.plan.precision)
        self.wall: dict[str, float] = self.state.setdefault("wall", {})
        self.histories: list[dict[str, Any]] = self.state.setdefault("histories", [])
        self.seeds = list(self.plan.evaluate.seeds)
        self.baselines = baselines(self.plan.evaluate)
        self.workers = default_workers(opts)
        self._data: PairedDataset | None = None

    def run(self) -> dict[str, Any]:
        self.stage("data", "data", self.build_data)
        self.train_and_evaluate()
        return self.write_report()

    # ---- data -------------------------------------------------------------------------
    def data_root(self) -> Path:
        return Path(os.environ.get(DATASETS_ENV) or self.out / "data")

    def data(self) -> PairedDataset:
        if self._data is None:
            self._data = dataset(self.program, self.plan, self.world, self.data_root(), self.opts.seed,
                                 self.opts.progress)
        return self._data

    def build_data(self) -> None:
        self.data()

    # ---- training and evaluation, seed by seed or side by side -------------------------
    def train_and_evaluate(self) -> None:
        """Each seed's `train:k` and `evaluate:k`. Seeds are independent (their own weights, batch
        order and episodes), so with several workers they run side by side, one process and one
        thread each: a CPV-Full batch is small convolutions that one thread runs best, and the
        other core was idle (docs/results/chapter6.md). Inline otherwise, and always where a test
        asks the run to stop (`stop_after`), which names stages in order."""
        pending = [(k, s) for k, s in enumerate(self.seeds)
                   if f"train:{k}" not in self.state["done"] or f"evaluate:{k}" not in self.state["done"]]
        workers = min(self.workers, len(pending))
        if workers <= 1 or self.opts.stop_after:
            work = SeedWork(self.program, self.plan, self.world, self.data(), self.out, self.opts.seed,
                            self.baselines, self.opts.stop_after, self.bars)
            for k, s in enumerate(self.seeds):
                self.stage(f"train:{k}", "training", partial(self.record_training, work, k, s))
                self.stage(f"evaluate:{k}", "evaluation", partial(work.evaluate, s))
            return
        self.data()  # built (or found) once here, loaded from the cache by each worker
        t0 = time.perf_counter()
        seconds = {"training": 0.0, "evaluation": 0.0}

        def finished(k: int, done: SeedDone) -> None:
            if done.history is not None:  # None where the seed was trained before a resume and only evaluated now
                self.record(done.history)
            seconds["training"] += done.train_s
            seconds["evaluation"] += done.evaluate_s
            self.state["done"] += [name for name in (f"train:{k}", f"evaluate:{k}") if name not in self.state["done"]]
            files.write_json(self.out / STATE, self.state)

        jobs = [SeedJob(str(self.opts.spec), self.opts.seed, self.opts.budget, str(self.out), str(self.data_root()),
                        k, s, f"train:{k}" in self.state["done"], self.plan.precision) for k, s in pending]
        run_side_by_side(jobs, workers, self.bars, finished)
        # the seeds overlapped: the phase's wall time, split between the two kinds as their own times were
        elapsed, busy = time.perf_counter() - t0, sum(seconds.values()) or 1.0
        for kind, t in seconds.items():
            self.wall[kind] = self.wall.get(kind, 0.0) + elapsed * t / busy
        self.state["seeds_side_by_side"] = workers
        files.write_json(self.out / STATE, self.state)

    def record_training(self, work: SeedWork, k: int, s: int) -> None:
        self.record(work.train(k, s))

    def record(self, history: dict[str, Any]) -> None:
        """One seed's training record, kept in seed order whatever order the seeds finish in."""
        self.histories[:] = sorted([h for h in self.histories if h["seed"] != history["seed"]] + [history],
                                   key=lambda h: self.seeds.index(h["seed"]))

    # ---- report -----------------------------------------------------------------------
    def write_report(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        evals = [json.loads((self.out / "eval" / f"seed{s}.json").read_text()) for s in self.seeds]
        rows: list[dict[str, Any]] = []
        reference: list[dict[str, Any]] = []
        for setting in self.plan.settings:
            for method in ("composed", *self.baselines, "expert"):
                per_seed = [100.0 * float(np.mean(e["cases"][setting.name][method])) for e in evals]
                row = {"world": setting.name, "split": "test", "method": method, "metric": METRIC,
                       "value": round(float(np.mean(per_seed)), 3), "std": round(float(np.std(per_seed)), 3),
                       "per_seed": [round(v, 3) for v in per_seed], "seeds": self.seeds,
                       "episodes": len(evals[0]["cases"][setting.name][method]), "horizon": setting.horizon}
                (reference if method == "expert" else rows).append(row)
        data = self.data()
        manifest = {"identity": self.identity, "spec_files_sha256": report.file_hashes(self.program.spec),
                    "seeds": {"run": self.opts.seed, "train": [1000 * self.opts.seed + s for s in self.seeds],
                              "evaluate_episodes": [10_000 + s for s in self.seeds]},
                    "plan": {"pairs": self.plan.train.demos, "batch": self.plan.train.batch,
                             "steps": self.histories[0]["steps"] if self.histories else None,
                             "validation": self.plan.train.validation, "image_peak": self.plan.peak,
                             "precision": self.plan.precision,
                             "constraints": [c.target for c in self.plan.train.constraints],
                             "episodes": self.plan.episodes, "actions": "sampled from the policy's categorical",
                             "seeds_side_by_side": self.state.get("seeds_side_by_side", 1)},
                    "data": data.manifest, "command": report.command_line(), "stages": self.state["done"]}
        rep: dict[str, Any] = {**self.identity, "results": rows, "reference": reference,
                               "training": [{k: v for k, v in h.items() if k != "history"}
                                            | {"final": h["history"][-1] if h["history"] else {}}
                                            for h in self.histories]}
        self.wall["report"] = time.perf_counter() - t0
        rep["wall_time_s"] = {**{k: round(v, 3) for k, v in self.wall.items()},
                              "total": round(sum(self.wall.values()), 3)}
        files.write_json(self.out / "manifest.json", manifest)
        files.write_text(self.out / "metrics.csv", metrics_csv(self.plan, evals))
        for s in self.seeds:
            files.write_folder(self.out / "checkpoints" / f"seed{s}", partial(_copy_files, seed_dir(self.out, s) / "final"))
        files.write_json(self.out / "report.json", rep)
        files.write_text(self.out / "report.md", markdown(rep, Path(self.opts.spec).stem, self.histories,
                                                          self.plan.precision))
        if "report" not in self.state["done"]:
            self.state["done"].append("report")
        files.write_json(self.out / STATE, self.state)
        return rep


def seed_dir(out: Path, s: int) -> Path:
    """Seed s's training folder: its `latest` checkpoint (with optimiser and sampler) and its `final` weights."""
    return out / "train" / f"seed{s}"


def dataset(program: Any, plan: SequencePlan, world: GridModel, root: Path, seed: int, progress: bool) -> PairedDataset:
    """The run's paired demonstrations, from the cache under `root` (built there on a miss)."""
    expert = plan.tasks.expert
    assert expert is not None
    return load_or_build(program.spec, world, expert.family, plan.train.demos, seed, root, expert.noise,
                         expert.steps_per_skill, progress=progress)


class SeedWork:
    """One seed's model: its training, resumable from its last checkpoint, and its
    evaluation. It reads and writes only that seed's files (`OUT/train/seedS/`,
    `OUT/eval/seedS.json`), so seeds can run in the pipeline's process one after
    another or in worker processes side by side, to the same files."""

    def __init__(self, program: Any, plan: SequencePlan, world: GridModel, data: PairedDataset, out: Path,
                 run_seed: int, methods: list[str], stop_after: str | None, bars: Any) -> None:
        self.program, self.plan, self.world, self.data, self.out = program, plan, world, data, out
        self.run_seed, self.baselines, self.stop_after, self.bars = run_seed, methods, stop_after, bars

    def policy(self, s: int, trained: bool = True) -> cpv.PlanPolicy:
        """The spec's policy with seed s's initial weights (and its trained ones when asked)."""
        bank = self.program.new_bank(1000 * self.run_seed + s)
        if trained:
            ckpt.load(bank, seed_dir(self.out, s) / "final")
        return cpv.PlanPolicy(self.program, bank=bank)

    def train(self, k: int, s: int) -> dict[str, Any]:
        """Train seed s's model, resuming from its last checkpoint; its training record."""
        bank = self.program.new_bank(1000 * self.run_seed + s)
        policy = cpv.PlanPolicy(self.program, bank=bank)
        trainer = cpv.Trainer(policy, self.world, self.data, self.plan.train, 1000 * self.run_seed + s,
                              self.plan.train.steps, self.plan.peak, self.plan.precision)
        folder = seed_dir(self.out, s)
        history: list[dict[str, float]] = []
        if (folder / "latest" / "trainer.json").is_file():
            ckpt.load(bank, folder / "latest")
            meta = json.loads((folder / "latest" / "trainer.json").read_text())
            trainer.load_state(load_file(str(folder / "latest" / "trainer.safetensors")), meta["trainer"])
            history = meta["history"]
        chunk = max(1, -(-trainer.total // CHECKPOINTS_PER_RUN))
        start = trainer.step  # > 0 where a resumed run continues from a checkpoint
        tick = self.bars.task(f"train seed {s} ({len(trainer.train_idx)} pairs)", trainer.total)
        tick(start, "")
        stop = None
        if self.stop_after and self.stop_after.startswith(f"train:{k}@"):
            stop = int(self.stop_after.partition("@")[2])
        t0 = time.perf_counter()
        while trainer.step < trainer.total:
            rows = trainer.run(trainer.step + chunk, lambda i, parts: tick(1, f"loss {parts['total']:.3f}"))
            val = trainer.validate()
            history.append({"step": trainer.step, **{f"train_{n}": float(np.mean([r[n] for r in rows])) for n in rows[0]},
                            **{f"val_{n}": v for n, v in val.items()}})
            tensors, meta = trainer.state()

            def fill(tmp: Path, tensors: dict[str, torch.Tensor] = tensors, meta: dict[str, Any] = meta) -> None:
                ckpt.save(bank, self.program, tmp)
                save_file(tensors, str(tmp / "trainer.safetensors"))
                files.write_json(tmp / "trainer.json", {"trainer": meta, "history": history})

            files.write_folder(folder / "latest", fill)
            if stop is not None and len(history) >= stop:
                raise Interrupted(f"stopped in train:{k} after {len(history)} checkpoints")
        files.write_folder(folder / "final", lambda tmp: ckpt.save(bank, self.program, tmp))
        return {"seed": s, "steps": trainer.total, "pairs": len(trainer.train_idx), "batch": trainer.batch,
                "resumed_at_step": start, "seconds_this_session": round(time.perf_counter() - t0, 2),
                "history": history}

    def evaluate(self, s: int) -> None:
        """Every case for seed s: the trained policy, the untrained one, the expert, on the same episodes."""
        trained, untrained = self.policy(s), self.policy(s, trained=False)  # `random`: the same seed's initial weights
        trained.eval()
        untrained.eval()
        results: dict[str, dict[str, list[bool]]] = {}
        tick = self.bars.task(f"evaluate seed {s}", len(self.plan.settings))
        for i, setting in enumerate(self.plan.settings):
            n = self.plan.episodes[setting.name]
            eps = cpv.episodes(self.world, setting, n, seed=10_000 + s + 100 * i)
            combine = setting.combine if isinstance(setting, CompositionSetting) else "sum"
            actors: dict[str, cpv.Actor] = {"composed": cpv.policy_actor(trained, combine, seed=s)}
            if "random" in self.baselines:
                actors["random"] = cpv.policy_actor(untrained, combine, seed=s)
            actors["expert"] = cpv.ExpertActor(self.world, eps)
            results[setting.name] = {m: cpv.rollout(self.world, eps, a, setting.horizon, self.plan.peak).tolist()
                                     for m, a in actors.items()}
            tick(1, setting.name)
        files.write_json(self.out / "eval" / f"seed{s}.json", {"seed": s, "cases": results})


# ---- seeds side by side: one spawned process per seed ------------------------------------
@dataclass(frozen=True)
class SeedJob:
    """What a worker needs to train and evaluate one seed (everything else it compiles or loads)."""

    spec: str
    run_seed: int
    budget: str
    out: str
    data_root: str
    k: int
    s: int
    trained: bool  # `train:k` already done (a resumed run): evaluate only
    precision: str  # the parent's plan's, resolved once for the run


@dataclass(frozen=True)
class SeedDone:
    history: dict[str, Any] | None  # None: trained before, evaluated only
    train_s: float
    evaluate_s: float


class _QueueBars:
    """A worker's progress bars: each call goes to the parent's bars through the queue."""

    def __init__(self, queue: Any, s: int) -> None:
        self.queue, self.s, self.n = queue, s, 0

    def task(self, description: str, total: int) -> Any:
        self.n += 1
        key = (self.s, self.n)
        self.queue.put(("task", key, description, total))
        return lambda n, note="": self.queue.put(("tick", key, n, note))


def _seed_worker(job: SeedJob, queue: Any) -> None:
    """A spawned process's body: train and evaluate one seed, report to the parent through `queue`."""
    try:
        exit_with_parent_thread()
        torch.set_num_threads(1)
        program = compile_spec(job.spec, seed=job.run_seed)
        plan = make_plan(program, job.budget, job.precision)
        world = compile_world(program.spec)
        data = dataset(program, plan, world, Path(job.data_root), job.run_seed, progress=False)
        work = SeedWork(program, plan, world, data, Path(job.out), job.run_seed, baselines(plan.evaluate), None,
                        _QueueBars(queue, job.s))
        t0 = time.perf_counter()
        history = None if job.trained else work.train(job.k, job.s)
        t1 = time.perf_counter()
        work.evaluate(job.s)
        queue.put(("done", job.k, SeedDone(history, t1 - t0, time.perf_counter() - t1)))
    except BaseException as e:  # noqa: BLE001 - every failure goes to the parent, which raises it
        try:
            payload: Any = pickle.dumps(e)
        except Exception:  # noqa: BLE001 - an exception that does not pickle goes as its text
            payload = pickle.dumps(RuntimeError(f"seed {job.s}: {e!r}"))
        queue.put(("error", job.k, payload, traceback.format_exc()))


def run_side_by_side(jobs: list[SeedJob], workers: int, bars: Any, finished: Callable[[int, SeedDone], None]) -> None:
    """Run the jobs in up to `workers` spawned processes at a time, their progress on `bars`;
    `finished(k, done)` as each seed completes. A failure in any worker stops the others
    (their checkpoints stay, for --resume) and is raised here, as is an interrupt."""
    ctx = mp.get_context("spawn")  # a forked torch/OpenMP runtime can deadlock
    queue = ctx.Queue()
    waiting = list(jobs)
    running: dict[int, Any] = {}  # job k -> its process
    ticks: dict[Any, Any] = {}
    seed_of = {j.k: j.s for j in jobs}

    def handle(msg: tuple[Any, ...]) -> None:
        if msg[0] == "task":
            ticks[msg[1]] = bars.task(msg[2], msg[3], alone=False)
        elif msg[0] == "tick":
            ticks[msg[1]](msg[2], msg[3])
        elif msg[0] == "done":
            running.pop(msg[1]).join()
            finished(msg[1], msg[2])
        else:
            running.pop(msg[1]).join()
            error = pickle.loads(msg[2])
            if not isinstance(error, CompoError | Interrupted):  # a bug: say where it happened
                error.add_note(f"in the worker of seed {seed_of[msg[1]]}:\n{msg[3]}")
            raise error

    try:
        while waiting or running:
            while waiting and len(running) < workers:
                job = waiting.pop(0)
                running[job.k] = proc = ctx.Process(target=_seed_worker, args=(job, queue), daemon=True,
                                                    name=f"compodsl-seed{job.s}")
                proc.start()
            try:
                handle(queue.get(timeout=1.0))
            except Empty:
                pass
            for k, proc in list(running.items()):
                if proc.exitcode is None or k not in running:
                    continue
                # an exited worker's messages are all in the queue by now (it flushes them as it exits)
                while k in running:
                    try:
                        handle(queue.get_nowait())
                    except Empty:
                        break
                if k in running:  # gone without a word: killed (out of memory, a signal)
                    raise CompoError(Diagnostic(
                        "E648", f"the worker training seed {seed_of[k]} exited with code {proc.exitcode} "
                        "before it finished", None,
                        "its last checkpoint is kept: run the same command again with --resume (with --workers 1 "
                        "to train the seeds one after another in this process)"))
    finally:
        for proc in running.values():
            proc.terminate()
        for proc in running.values():
            proc.join()


def _copy_files(src: Path, dst: Path) -> None:
    for f in src.iterdir():
        shutil.copy2(f, dst / f.name)


def metrics_csv(plan: SequencePlan, evals: list[dict[str, Any]]) -> str:
    lines = ["case,method,seed,episode,success"]
    for e in evals:
        for setting in plan.settings:
            for method, outcomes in e["cases"][setting.name].items():
                lines += [f"{setting.name},{method},{e['seed']},{i},{int(v)}" for i, v in enumerate(outcomes)]
    return "\n".join(lines) + "\n"


def markdown(rep: dict[str, Any], variant: str, histories: list[dict[str, Any]], precision: str) -> str:
    """Our Table 6.1 row(s) beside the thesis' table."""
    by = {(r["world"], r["method"]): r for r in [*rep["results"], *rep["reference"]]}
    cases = list(dict.fromkeys(r["world"] for r in rep["results"]))
    head = "| model | " + " | ".join(_header(c) for c in cases) + " |"
    rule = "|---" * (len(cases) + 1) + "|"

    def cell(case: str, method: str) -> str:
        r = by.get((case, method))
        return f"{r['value']:.0f}±{r['std']:.0f}" if r else "–"

    row_name = VARIANT_ROWS.get(variant, variant)
    lines = [f"# {rep['spec']}: Table 6.1 ({rep['budget']} budget, seeds {rep['results'][0]['seeds']})", "",
             f"Success % (mean ± std over seeds; {rep['results'][0]['episodes']} episodes per case and seed; "
             "actions sampled from the policy).", "", "## This run", "", head, rule,
             f"| **{row_name} (ours)** | " + " | ".join(cell(c, "composed") for c in cases) + " |",
             "| untrained network | " + " | ".join(cell(c, "random") for c in cases) + " |",
             "| expert told the tasks | " + " | ".join(cell(c, "expert") for c in cases) + " |", "",
             "## Thesis Table 6.1 (3 seeds)", "", "| model | " + " | ".join(THESIS_HEADERS) + " |",
             "|---" * 7 + "|"]
    for name, vals in THESIS_6_1.items():
        mark = "**" if name == row_name else ""
        lines.append(f"| {mark}{name}{mark} | " + " | ".join(f"{m:.0f}±{sd:.0f}" for m, sd in vals) + " |")
    forward = "bfloat16 autocast" if precision == "bf16" else "float32"
    lines += ["", "## Training", "", f"Forward pass in {forward} (the train block's `precision`).", "",
              "| seed | steps | pairs | batch | train imitation | held-out imitation |",
              "|---|---|---|---|---|---|"]
    for h in histories:
        last = h["history"][-1] if h["history"] else {}
        lines.append(f"| {h['seed']} | {h['steps']} | {h['pairs']} | {h['batch']} | "
                     f"{last.get('train_imitation', float('nan')):.3f} | {last.get('val_imitation', float('nan')):.3f} |")
    wall = rep.get("wall_time_s", {})
    lines += ["", "Wall time (s): " + ", ".join(f"{k} {v:.1f}" for k, v in wall.items()), ""]
    return "\n".join(lines)


def _header(case: str) -> str:
    return THESIS_HEADERS[THESIS_CASES.index(case)] if case in THESIS_CASES else case
