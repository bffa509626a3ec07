"""The run plan: a spec's `train` and `evaluate` blocks at one budget, typed.

Takes a compiled `Program` and a budget name and returns a `RunPlan`: the
train settings with the budget's overrides applied, the validated
parameters of the expert(s), method, optimiser, metric and baselines.
Everything later stages need from the spec is read here, once, so that a
mistake (a missing budget, a task no expert demonstrates, a baseline of an unknown
DoV) is a diagnostic at the spec line before any simulation starts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from compodsl import ir, registry
from compodsl.errors import CompoError, Diagnostic, did_you_mean
from compodsl.evaluate import nested_params, py_value, settings_model
from compodsl.program import Program
from compodsl.spans import Span
from compodsl.vocabulary.blocks import EvaluateSettings, TrainSettings
from compodsl.vocabulary.types import CallValue, DeclRef
from compodsl.worlds import World

#: Used when the spec gives no `validation` fraction (and no `patience`:
#: a tenth of a round's epochs, at least 3): a run always holds out
#: episodes to stop on, so a `full` budget cannot overfit silently.
DEFAULT_VALIDATION = 0.1

#: Metrics the evaluation stage measures: the fingertip's distance to the
#: task's target (Table 3.1) and the task object's distance to its goal
#: (Table 3.2, the drawer's remaining travel; compodsl.runtime.evaluate).
MEASURED_METRICS = ("final_distance", "object_distance")

#: make_plan's diagnostics about what `compodsl run` does not run yet (a method,
#: optimiser, metric or baseline kind, a spec of PPO blocks alone) rather than about the spec: `compodsl
#: check` leaves them to `run`, so a valid spec for another runner checks clean.
NOT_RUN_YET = frozenset({"E615", "E616", "E617", "E619", "E629"})


@dataclass(frozen=True)
class ExpertChoice:
    kind: str
    params: Any  # the validated expert schema
    handles: tuple[str, ...]

    def as_job(self) -> tuple[str, dict[str, Any]]:
        """Plain data for a worker process: kind and parameters."""
        return self.kind, self.params.model_dump()


@dataclass(frozen=True)
class Baseline:
    """A comparison method: `random` (untrained weights) or `wrong:<dov>=<value>`."""

    label: str
    kind: str
    dov: str | None = None
    value: str | None = None


@dataclass(frozen=True)
class RunPlan:
    budget: str
    train: TrainSettings
    experts: tuple[ExpertChoice, ...]
    dagger: int
    noise: float
    lr: float
    weight_decay: float
    betas: tuple[float, float]
    validation: float
    patience: int
    evaluate: EvaluateSettings
    metric: str
    metric_last: int
    baselines: tuple[Baseline, ...]
    conditions: int | None = None  # the universe's `conditions = N`: test position i is fixed layout i mod N
    warnings: tuple[Diagnostic, ...] = ()  # what `compodsl check` and `compodsl run` print (W630)

    @property
    def rounds(self) -> int:
        """Collection/training rounds: the expert's, then one per DAgger relabelling."""
        return self.dagger + 1

    @property
    def epochs_per_round(self) -> int:
        """The budget's `epochs` split over the rounds (each warm-starts from the last)."""
        return _per_round(self.train.epochs, self.rounds)

    @property
    def updates_per_round(self) -> int | None:
        """The budget's `updates` (optimiser steps in all) split over the rounds, if set."""
        return None if self.train.updates is None else _per_round(self.train.updates, self.rounds)

    def expert_for(self, program: Program, world: World) -> ExpertChoice:
        from compodsl.scene import lower

        task = lower(program.spec, world, program.universe.name).task
        kind = task.kind if task is not None else None
        choice = _expert_of(self.experts, kind)
        if choice is None:  # make_plan checked every task the universe can give; a world cannot bring another
            raise _no_expert([f"`{kind}` (world `{world.name}`)"], [kind], None)
        return choice


def _expert_of(experts: tuple[ExpertChoice, ...], kind: str | None) -> ExpertChoice | None:
    """The first expert that demonstrates tasks of `kind` (one that names no kinds handles all)."""
    return next((e for e in experts if not e.handles or kind in e.handles), None)


def _no_expert(what: list[str], kinds: list[str | None], span: Any) -> CompoError:
    fits = sorted({k.name for k in registry.kinds("expert") for kind in kinds
                   if kind in getattr(k.schema, "handles", ())})
    return CompoError(Diagnostic("E612", "no expert of the train block demonstrates " + ", ".join(what), span,
                                 "add an expert that handles " + ("it" if len(what) == 1 else "them") +
                                 (", e.g. one of: " + ", ".join(fits) if fits else "")))


def _check_experts(program: Program, experts: tuple[ExpertChoice, ...], span: Any) -> None:
    """Every task a world of the universe can have has an expert (E612), checked on the
    universe's tasks rather than world by world, before anything is simulated."""
    from compodsl.scene import universe_tasks

    missing: dict[str, list[str]] = {}  # task kind -> the universe's tasks of that kind
    for name, call, _ in universe_tasks(program.spec, program.universe):
        if _expert_of(experts, call.fn) is None:
            missing.setdefault(call.fn, []).append(name)
    if missing:
        raise _no_expert([f"`{kind}` (task{'s' if len(names) > 1 else ''} {', '.join(f'`{n}`' for n in names)})"
                          for kind, names in missing.items()], list(missing), span)


def is_task_sequence(spec: ir.Spec) -> bool:
    """Is this a task-sequence spec (a `cpv` train block or Table 6.1 cases), which
    `compodsl.runtime.sequence_run` runs instead of this plan?"""
    for tr in spec.of_kind(ir.Train):
        if any(s.name == "method" and isinstance(s.value, ir.Call) and s.value.fn == "cpv" for s in tr.settings):
            return True
    return any(isinstance(c.value, ir.Call) and c.value.fn in ("sequence", "compose")
               for ev in spec.of_kind(ir.Evaluate) for c in ev.cases)


def _per_round(total: int, rounds: int) -> int:
    """A budget's total split over the rounds, rounded up, at least 1."""
    return max(1, -(-total // rounds))


def _one(spec: ir.Spec, cls: type[Any], what: str) -> Any:
    blocks = spec.of_kind(cls)
    if not blocks:
        raise CompoError(Diagnostic("E610", f"`{spec.file}` has no `{what}` block; `compodsl run` needs one", None,
                                    f"add a `{what} {{ ... }}` block (see specs/modular/reach_positions.compo)"))
    return blocks[0]


def _with_budget(block: ir.Train | ir.Evaluate, budget: str, required: bool) -> tuple[ir.Setting, ...]:
    chosen = ir.budget_named(block, budget)
    if chosen is None and required and block.budgets:
        names = [b.name for b in block.budgets]
        raise CompoError(Diagnostic("E611", f"the `{block.kind}` block has no budget `{budget}`", block.span,
                                    did_you_mean(budget, names) or "its budgets: " + ", ".join(names)))
    return tuple(ir.at_budget(block, chosen).values())


def _call(value: Any, role: str) -> tuple[str, Any]:
    if not isinstance(value, CallValue):
        raise CompoError(Diagnostic("E613", f"expected a {role} call, found `{value}`", getattr(value, "span", None)))
    return value.fn, nested_params(value)


def make_plan(program: Program, budget: str) -> RunPlan:
    spec = program.spec
    trains = spec.of_kind(ir.Train)
    supervised = [b for b in trains if not is_finetune(b)]
    if trains and not supervised:
        names = ", ".join(f"`{b.name}`" for b in trains)
        raise CompoError(Diagnostic(
            "E629", f"every train block of the spec is PPO fine-tuning ({names}); `compodsl run` first trains the "
            "modules from an expert's demonstrations", trains[0].span,
            "add a train block with `expert = ...` and `method = supervised(...)`; the PPO blocks run after it "
            "(see specs/modular/manipulation.compo)"))
    train_block = supervised[0] if supervised else _one(spec, ir.Train, "train")
    evaluations = [b for b in spec.of_kind(ir.Evaluate) if _curve_metric(b, spec) is None]
    eval_block = evaluations[0] if evaluations else _one(spec, ir.Evaluate, "evaluate")
    t_settings = _with_budget(train_block, budget, required=True)
    train = settings_model("train", t_settings, spec)
    e_settings = _with_budget(eval_block, budget, required=False)
    evaluate = settings_model("evaluate", e_settings, spec)
    assert isinstance(train, TrainSettings) and isinstance(evaluate, EvaluateSettings)
    raw = {s.name: py_value(s.value, spec) for s in t_settings}

    expert_values = raw.get("expert")
    if expert_values is None:
        raise CompoError(Diagnostic("E614", "the train block names no `expert`", train_block.span,
                                    "add e.g. `expert = reach_osc(gain = 8.0)`"))
    experts = []
    for v in expert_values if isinstance(expert_values, list) else [expert_values]:
        kind, p = _call(v, "expert")
        experts.append(ExpertChoice(kind, p, tuple(getattr(type(p), "handles", ()))))
    _check_experts(program, tuple(experts), next(s.span for s in t_settings if s.name == "expert"))

    dagger, noise = 0, 0.0
    if "method" in raw:
        kind, m = _call(raw["method"], "method")
        if kind != "supervised":
            raise CompoError(Diagnostic("E615", f"method `{kind}` is not run by `compodsl run` yet", raw["method"].span,
                                        "use `method = supervised(dagger = 2, noise = 0.1)`"))
        dagger, noise = int(m.dagger), float(m.noise)
    lr, wd, betas = 1e-3, 0.0, (0.9, 0.999)
    if "optimizer" in raw:
        kind, o = _call(raw["optimizer"], "optimizer")
        if kind != "adam":
            raise CompoError(Diagnostic("E616", f"optimizer `{kind}` is not supported by `compodsl run` yet",
                                        raw["optimizer"].span, "use `optimizer = adam(lr = 0.001)`"))
        lr, wd, betas = float(o.lr), float(o.weight_decay), tuple(o.betas)

    e_raw = {s.name: py_value(s.value, spec) for s in eval_block.settings}
    metric_value = e_raw.get("metric")
    metric, last = "final_distance", 5
    if metric_value is not None:
        first = metric_value[0] if isinstance(metric_value, list) else metric_value
        metric, mp = _call(first, "metric")
        if metric not in MEASURED_METRICS:
            raise CompoError(Diagnostic("E617", f"metric `{metric}` is not measured by `compodsl run` yet",
                                        first.span, "measured: " + ", ".join(f"{m}(last = 5)"
                                                                             for m in MEASURED_METRICS)))
        last = int(mp.last)
    baselines = tuple(_baseline(v, program) for v in e_raw.get("baselines", []))
    validation = float(train.validation) or DEFAULT_VALIDATION
    per_round = _per_round(train.epochs, dagger + 1)
    patience = int(train.patience) if train.patience else max(3, per_round // 10)
    conditions = settings_model("universe", program.universe.settings, spec).conditions  # type: ignore[attr-defined]
    replays = _replayed_episodes(program.universe, conditions, evaluate, e_settings, eval_block.span)
    return RunPlan(budget, train, tuple(experts), dagger, noise, lr, wd, betas, validation, patience,
                   evaluate, metric, last, baselines, conditions, replays)


def _replayed_episodes(universe: ir.Universe, conditions: int | None, evaluate: EvaluateSettings,
                       settings: tuple[ir.Setting, ...], block: Span | None) -> tuple[Diagnostic, ...]:
    """W630: under `conditions = N` a test episode is fixed by its position mod N (the
    layout; every policy and baseline acts deterministically, and so do the simulators), so
    a position past the N-th, a second episode or a second evaluation seed replays an
    episode exactly, and the report's mean and standard error would count the replay."""
    if not conditions:
        return ()
    n, positions = conditions, evaluate.positions
    repeats = []
    if positions > n:
        which = f"position {n + 1} replays layout 1" if positions == n + 1 else \
            f"positions {n + 1}-{positions} replay layouts 1-{min(positions - n, n)}"
        repeats.append(("positions", f"{which} (position i + {n} is position i again)"))
    if evaluate.episodes > 1:
        repeats.append(("episodes", f"`episodes = {evaluate.episodes}` runs each test episode {evaluate.episodes} times"))
    if len(evaluate.seeds) > 1:
        repeats.append(("seeds", f"`seeds = {list(evaluate.seeds)}` runs each test episode once per seed"))
    if not repeats:
        return ()
    given = {s.name: s.span for s in settings}
    span = next((given[name] for name, _ in repeats if name in given), block)
    return (Diagnostic(
        "W630", f"universe `{universe.name}` has `conditions = {n}`, so a test episode is fixed by its position's "
        f"layout: {'; '.join(why for _, why in repeats)}. The replays are the same episodes, counted again in the "
        "mean and its standard error", span,
        f"evaluate each layout once (`positions = {min(positions, n)}`, `episodes = 1`, one seed), or remove "
        "`conditions` to test on fresh layouts", severity="warning"),)


def _baseline(v: Any, program: Program) -> Baseline:
    name = v.fn if isinstance(v, CallValue) else str(v)
    if name == "random":
        return Baseline("random", "random")
    if name == "wrong" and isinstance(v, CallValue) and v.args and isinstance(v.args[0], DeclRef):
        dov, _, value = v.args[0].target.rpartition(".")
        space = program.compilation.need_worlds().space
        if dov not in space.dovs:
            raise CompoError(Diagnostic("E618", f"`wrong({v.args[0].target})`: `{dov}` is not a DoV of the universe",
                                        v.span, did_you_mean(dov, space.dovs)))
        return Baseline(f"wrong:{dov}={value}", "wrong", dov, value)
    raise CompoError(Diagnostic("E619", f"baseline `{name}` is not run by `compodsl run` yet",
                                getattr(v, "span", None), "supported: random, wrong(<dov>.<value>)"))


# ---- PPO fine-tuning (Fig 3.7) -----------------------------------------------------
@dataclass(frozen=True)
class FinetunePlan:
    """One `method = ppo(...)` train block at one budget: where its policy
    starts (`init`: the supervised block's modules `composed` for the world,
    those modules with one DoV's module swapped (`wrong`, `swap`), or fresh
    weights: `scratch`), whether the cost's shaping terms count, and PPO's
    settings. `curve_every` comes from a `learning_curve` evaluate block
    that lists this block in its `runs` (0: none does)."""

    name: str
    worlds: tuple[str, ...]
    init: str
    swap: tuple[str, str] | None
    shaping: bool
    steps: int
    steps_per_update: int
    epochs: int
    minibatch: int
    clip: float
    gamma: float
    lam: float
    entropy: float
    std: float
    lr: float
    betas: tuple[float, float]
    after: tuple[str, ...]
    curve_every: int


def is_finetune(block: ir.Train) -> bool:
    """A train block whose method is `ppo(...)`."""
    method = next((s.value for s in block.settings if s.name == "method"), None)
    return isinstance(method, ir.Call) and method.fn == "ppo"


def _curve_metric(block: ir.Evaluate, spec: ir.Spec) -> Any:
    """The block's `learning_curve(...)` metric call, or None."""
    raw = {s.name: py_value(s.value, spec) for s in block.settings}
    metric = raw.get("metric")
    for v in metric if isinstance(metric, list) else [metric]:
        if isinstance(v, CallValue) and v.fn == "learning_curve":
            return v
    return None


def finetune_plans(program: Program, budget: str, supervised: str | None) -> tuple[FinetunePlan, ...]:
    """Every PPO train block of the spec, validated against the program
    (`supervised` is the name of the block whose modules `composed` and
    `wrong` start from)."""
    spec = program.spec
    curves: dict[str, int] = {}
    for block in spec.of_kind(ir.Evaluate):
        call = _curve_metric(block, spec)
        if call is None:
            continue
        _, curve = _call(call, "metric")
        if curve.of != "cost":
            raise CompoError(Diagnostic("E615", f"`learning_curve(of = \"{curve.of}\")` is not measured by "
                                        "`compodsl run` yet", call.span, "use `learning_curve(of = \"cost\")`"))
        runs = settings_model("evaluate", block.settings, spec).runs  # type: ignore[attr-defined]
        for name in runs:
            curves[name] = int(curve.every)
    plans = []
    names = [b.name for b in spec.of_kind(ir.Train) if b.name]
    for block in spec.of_kind(ir.Train):
        if not is_finetune(block):
            continue
        settings = _with_budget(block, budget, required=True)
        train = settings_model("train", settings, spec)
        assert isinstance(train, TrainSettings)
        raw = {s.name: py_value(s.value, spec) for s in settings}
        _, m = _call(raw["method"], "method")
        init, swap = m.init.fn, None
        if init == "random":
            init = "scratch"  # the same thing: the architecture with fresh weights
        if init == "wrong":
            ref = m.init.args[0] if m.init.args else None
            if not isinstance(ref, DeclRef):
                raise CompoError(Diagnostic("E613", "expected `wrong(<dov>.<value>)`", m.init.span))
            b = _baseline(m.init, program)
            assert b.dov is not None and b.value is not None
            swap = (b.dov, b.value)
        if init in ("composed", "wrong") and (supervised is None or supervised not in train.after):
            raise CompoError(Diagnostic(
                "E651", f"train block `{block.name}` starts from trained modules (`init = {init}`) but does not "
                "name the block that trains them in `after`", block.span,
                f"add `after = [\"{supervised}\"]`" if supervised else "add a supervised train block"))
        for name in train.after:
            if name not in names:
                raise CompoError(Diagnostic("E651", f"`after` names no train block `{name}`", block.span,
                                            did_you_mean(name, names) or "train blocks: " + ", ".join(names)))
        if not isinstance(train.worlds, list) or not train.worlds:
            raise CompoError(Diagnostic("E620", f"PPO block `{block.name}` needs `worlds = [...]` (the worlds "
                                        "it fine-tunes on, e.g. the held-out one)", block.span,
                                        "add e.g. `worlds = [\"arm3/horizontal\"]`"))
        worlds = tuple(program.world(w).name for w in train.worlds)
        if len(worlds) != 1:
            raise CompoError(Diagnostic("E620", f"PPO block `{block.name}` lists {len(worlds)} worlds; PPO "
                                        "fine-tunes one world's policy", block.span,
                                        "give one world per PPO block"))
        if train.steps is None:
            raise CompoError(Diagnostic("E652", f"PPO block `{block.name}` has no `steps` at budget `{budget}`",
                                        block.span, "add e.g. `budget quick { steps = 4096 }`"))
        lr, betas = 3e-4, (0.9, 0.999)
        if "optimizer" in raw:
            kind, o = _call(raw["optimizer"], "optimizer")
            if kind != "adam":
                raise CompoError(Diagnostic("E616", f"optimizer `{kind}` is not supported by `compodsl run` yet",
                                            raw["optimizer"].span, "use `optimizer = adam(lr = 0.0003)`"))
            lr, betas = float(o.lr), tuple(o.betas)
        plans.append(FinetunePlan(
            str(block.name), worlds, init, swap, bool(m.shaping), int(train.steps), int(m.steps_per_update),
            int(m.epochs), int(m.minibatch), float(m.clip), float(m.gamma), float(m.lam), float(m.entropy),
            float(m.std), lr, betas, tuple(train.after), curves.get(str(block.name), 0)))
    return tuple(plans)
