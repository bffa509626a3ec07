"""Plan-vector models on the crafting world (thesis §6.3, §6.5): batches,
training from the spec's constraints, and Table 6.1's rollouts.

Takes a compiled `Program` of a crafting spec (`specs/cpv/crafting*.compo`),
the grid world it declares and a `PairedDataset`. The networks are the
program's `ModuleBank` (the policy module and the embeddings, lowered by
`compodsl.lower`); nothing here knows whether a variant is CPV, TE, TECNet
or Naive: a batch is a dict of tensors keyed by the paths the spec writes
(`obs.image`, `episode.first.image`, `episode.t.image`, `episode.last.image`,
`ref.first.image`, `ref.last.image`, `demo.action`), the policy reads the
paths its module declares, and the loss is the sum of the train block's
constraints (`constraint_losses`) with the policy's logits as `action`.

Composition (Table 6.1's "a + b"): with several references, every
sub-expression of a policy input that reads only `ref.*` (for CPV,
`g(ref.first.image, ref.last.image)`) is evaluated per reference and summed
(`combine = "sum"`); with `combine = "mean"` the references' frames are
averaged first (the Naive model, which has no plan vector).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from compodsl_grid import ACTIONS, GridModel, GridState, render
from compodsl_grid.dynamics import step_batch
from compodsl_grid.state import reset_state
from numpy.typing import NDArray
from torch import Tensor, nn

from compodsl import ir
from compodsl.datasets import PairedDataset
from compodsl.errors import CompoError, Diagnostic, did_you_mean
from compodsl.evaluate import nested_params, params, settings_model
from compodsl.lower.arith import evaluate
from compodsl.lower.losses import ConstraintLoss, constraint_losses
from compodsl.planner import Expert, demonstrate, min_counts
from compodsl.sequences import CompositionSetting, EvalSetting, SequenceSetting, Task, progress
from compodsl.vocabulary.blocks import TrainSettings
from compodsl.vocabulary.grid import GridImage
from compodsl.vocabulary.learning import Adam, Sgd
from compodsl.vocabulary.types import CallValue

Batch = dict[str, Tensor]
REF = "ref"
PICKUP = ACTIONS.index("pickup")


class CpvError(CompoError):
    stage = "plan vectors"


def frames(model: GridModel, states: GridState, peak: float = 1.0) -> Tensor:
    """Images of a batch of states as float (B, H, W, 3) in [0, peak]
    (`grid_image(peak = ...)`: the authors' networks read 0-255)."""
    return torch.from_numpy(render(model, states)).float().mul_(peak / 255.0)


def image_peak(spec: ir.Spec) -> float:
    """The `peak` of the spec's `grid_image` observation (1.0 when none is declared)."""
    for owner in [spec, *spec.library.values()]:
        for obs in owner.of_kind(ir.Observation):
            for f in obs.fields:
                v = f.value
                if isinstance(v, ir.Call) and v.fn == "grid_image":
                    p = params(v, owner)
                    assert isinstance(p, GridImage)
                    return float(p.peak)
    return 1.0


# ---- the policy, read by path ---------------------------------------------------------
class PlanPolicy(nn.Module):
    """The spec's policy for its one crafting world, fed a batch keyed by path.

    (`WorldPolicy.forward` reads observation fields by name only, so
    `episode.first.image` and `obs.image` would be the same tensor; this runs
    the same bank members but reads each input by its full path.)"""

    def __init__(self, program: Any, world: str | None = None, bank: Any = None) -> None:
        super().__init__()
        policy = program.policy(world or program.worlds[0], bank)
        self.policy = policy
        self.table = policy.table
        self.program = program

    def forward(self, batch: Batch, combine: str = "sum", embeddings: Any = None) -> Tensor:
        outputs: dict[str, Tensor] = {}
        p = self.policy
        embeddings = embeddings if embeddings is not None else p.embeddings
        for n in p.order:
            fs = self.table.families[n]
            ins = []
            for plan, path in zip(p.plans[n], fs.input_paths, strict=True):
                if plan.kind == "module":
                    ins.append(outputs[plan.name])
                elif plan.kind == "expr":
                    assert plan.expr is not None
                    ins.append(_evaluate(plan.expr, batch, embeddings, combine))
                else:
                    ins.append(_read(batch, path, combine))
            outputs[n] = p.parts[n](ins)
        return outputs[p.root]


def _refs_only(v: ir.Value) -> bool:
    """Does the expression read references and nothing else?"""
    refs: list[str] = []

    def walk(x: Any) -> None:
        if isinstance(x, ir.Ref):
            refs.append(x.target)
        elif isinstance(x, ir.Call):
            for a in x.args:
                walk(a)
        elif isinstance(x, ir.BinOp):
            walk(x.left)
            walk(x.right)
        elif isinstance(x, ir.Neg):
            walk(x.operand)

    walk(v)
    return bool(refs) and all(r == REF for r in refs)


def _read(batch: Batch, path: str, combine: str) -> Tensor:
    x = batch[path]
    if path.startswith(REF + ".") and x.dim() == 5:  # (B, R, H, W, C): several references
        if combine != "mean":
            raise CpvError(Diagnostic("E641", f"`{path}` goes into the policy directly, so references cannot be "
                                      "summed as plan vectors", None, 'compose with `combine = "mean"`'))
        return x.mean(dim=1)
    return x


def _slot_reader(batch: Batch, i: int) -> Callable[[ir.Ref], Tensor]:
    """Read reference number i of a composed batch."""
    return lambda r: batch[r.text][:, i]


def _evaluate(v: ir.Value, batch: Batch, embeddings: nn.ModuleDict, combine: str) -> Tensor:
    n_refs = next((t.shape[1] for k, t in batch.items() if k.startswith(REF + ".") and t.dim() == 5), 0)
    if n_refs and _refs_only(v) and combine == "sum":
        return sum((evaluate(v, _slot_reader(batch, i), embeddings) for i in range(n_refs)), start=torch.zeros(()))
    if isinstance(v, ir.BinOp) and n_refs:
        a, b = _evaluate(v.left, batch, embeddings, combine), _evaluate(v.right, batch, embeddings, combine)
        return {"+": a + b, "-": a - b, "*": a * b, "/": a / b}[v.op]
    if isinstance(v, ir.Neg) and n_refs:
        return -_evaluate(v.operand, batch, embeddings, combine)
    return evaluate(v, lambda r: _read(batch, r.text, combine), embeddings)


# ---- training batches -----------------------------------------------------------------
@dataclass(frozen=True)
class _Side:
    states: GridState
    actions: NDArray[np.int8]
    offsets: NDArray[np.int64]


def training_batch(model: GridModel, data: PairedDataset, pairs: NDArray[np.int64], rng: np.random.Generator,
                   swap: bool = True, peak: float = 1.0) -> Batch:
    """One sample per pair: a random step t of its demonstration. With `swap`,
    each pair is used either way round with equal odds (the reference is
    imitated and the demonstration shown), as the authors' loader does."""
    n = len(pairs)
    flip = rng.random(n) < 0.5 if swap else np.zeros(n, bool)
    demo_side = _Side(data.states, data.actions, data.offsets)
    ref_side = _Side(data.ref_states, data.ref_actions, data.ref_offsets)

    def pick(index: Callable[[_Side], NDArray[np.int64]], side_of: NDArray[np.bool_]) -> GridState:
        """States from the demo side, or from the reference side where `side_of`."""
        out = demo_side.states.take(index(demo_side))
        if side_of.any():
            out.put(np.flatnonzero(side_of), ref_side.states.take(index(ref_side)[side_of]))
        return out

    u = rng.random(n)
    def step(side: _Side) -> NDArray[np.int64]:
        starts, ends = side.offsets[pairs], side.offsets[pairs + 1] - 1
        return starts + (u * (ends - starts)).astype(np.int64)  # a state with an action

    def first(side: _Side) -> NDArray[np.int64]:
        return side.offsets[pairs]

    def last(side: _Side) -> NDArray[np.int64]:
        return side.offsets[pairs + 1] - 1

    def view(states: GridState) -> Tensor:
        return frames(model, states, peak)

    now = view(pick(step, flip))
    actions = np.where(flip, ref_side.actions[step(ref_side)], demo_side.actions[step(demo_side)])
    return {
        "obs.image": now,
        "episode.t.image": now,  # the homomorphism loss splits the episode at the observed step
        "episode.first.image": view(pick(first, flip)),
        "episode.last.image": view(pick(last, flip)),
        "ref.first.image": view(pick(first, ~flip)),
        "ref.last.image": view(pick(last, ~flip)),
        "demo.action": torch.from_numpy(actions.astype(np.int64)),
    }


@dataclass
class TrainResult:
    steps: int
    seconds: float
    losses: list[dict[str, float]] = field(default_factory=list)  # per step: each constraint and the total


def train_settings(spec: ir.Spec, budget: str | None = None) -> TrainSettings:
    """The spec's train block at a budget (the budget's settings override the block's)."""
    blocks = spec.of_kind(ir.Train)
    if not blocks:
        raise CpvError(Diagnostic("E642", "the spec has no `train` block", spec.span, "add `train { ... }`"))
    block = blocks[0]
    chosen = ir.budget_named(block, budget)
    if budget is not None and chosen is None:
        names = [b.name for b in block.budgets]
        raise CpvError(Diagnostic("E643", f"the train block has no budget `{budget}`", block.span,
                                  did_you_mean(budget, names) or "its budgets: " + ", ".join(names)))
    settings = ir.at_budget(block, chosen)
    ts = settings_model("train", tuple(settings.values()), spec)
    assert isinstance(ts, TrainSettings)
    return ts


class Trainer:
    """One model's training: the train block's optimizer on the sum of its constraints,
    each batch one random step of `batch` random training pairs. Its whole
    state (weights, optimiser moments, sampler) goes into `state()` and back
    through `load_state()`, so a resumed run continues exactly where it stopped.
    With `precision = "bf16"` the forward runs under bfloat16 autocast (weights,
    gradients, optimiser and losses in float32; validation in float32), as
    the modular runtime trains (`compodsl.runtime.train`)."""

    def __init__(self, policy: PlanPolicy, model: GridModel, data: PairedDataset, settings: TrainSettings,
                 seed: int = 0, steps: int | None = None, peak: float = 1.0, precision: str = "fp32") -> None:
        torch.manual_seed(seed)
        self.policy, self.model, self.data, self.peak = policy, model, data, peak
        self.precision = precision  # of the training forward: "bf16" runs it under bfloat16 autocast
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self.losses = selected_losses(policy.program, settings)
        self.opt = optimizer(list(policy.parameters()), settings.optimizer)
        self.train_idx, self.val_idx = data.split(settings.validation)
        self.batch = min(settings.batch, len(self.train_idx))
        per_epoch = max(1, len(self.train_idx) // settings.batch)
        self.total = steps if steps is not None else settings.epochs * per_epoch
        self.step = 0

    def run(self, until: int, log: Callable[[int, dict[str, float]], None] | None = None) -> list[dict[str, float]]:
        """Train up to step `until` (at most `total`); the losses of each step."""
        out = []
        self.policy.train()
        while self.step < min(until, self.total):
            pairs = self.rng.choice(self.train_idx, size=self.batch, replace=False)
            parts = self.update(training_batch(self.model, self.data, pairs, self.rng, peak=self.peak))
            out.append(parts)
            if log is not None:
                log(self.step, parts)
            self.step += 1
        return out

    def update(self, batch: Batch) -> dict[str, float]:
        """One optimiser step on one batch, the forward in the trainer's precision; its losses."""
        self.opt.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            loss, parts = objective(self.policy, self.losses, batch)
        loss.backward()
        self.opt.step()
        return parts

    def validate(self, batches: int = 4) -> dict[str, float]:
        """Mean constraint losses on held-out pairs (the same samples every call)."""
        idx = self.val_idx if len(self.val_idx) else self.train_idx
        rng = np.random.Generator(np.random.PCG64(12345))
        rows = []
        self.policy.eval()
        with torch.no_grad():
            for _ in range(batches):
                pairs = rng.choice(idx, size=min(self.batch, len(idx)), replace=False)
                rows.append(objective(self.policy, self.losses, training_batch(self.model, self.data, pairs, rng,
                                                                               peak=self.peak))[1])
        self.policy.train()
        return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}

    def state(self) -> tuple[dict[str, Tensor], dict[str, Any]]:
        """The optimiser's tensors and everything else as JSON-able data."""
        opt = self.opt.state_dict()
        # SGD without momentum keeps `momentum_buffer = None`: nothing to save
        tensors = {f"{i}.{k}": v.contiguous() for i, st in opt["state"].items() for k, v in st.items()
                   if v is not None}
        tensors["torch_rng"] = torch.get_rng_state()
        meta = {"step": self.step, "rng": self.rng.bit_generator.state, "param_groups": opt["param_groups"],
                "slots": {str(i): sorted(k for k, v in st.items() if v is not None) for i, st in opt["state"].items()}}
        return tensors, meta

    def load_state(self, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
        state = {int(i): {k: tensors[f"{i}.{k}"] for k in keys} for i, keys in meta["slots"].items()}
        self.opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
        torch.set_rng_state(tensors["torch_rng"])
        self.rng.bit_generator.state = meta["rng"]
        self.step = int(meta["step"])


def optimizer(parameters: list[nn.Parameter], call: CallValue | None) -> torch.optim.Optimizer:
    """The train block's `optimizer` with every parameter it sets (default: `adam()`):
    `adam(lr, weight_decay, betas)` or `sgd(lr, momentum, weight_decay)`."""
    o = nested_params(call) if call is not None else Adam()
    if isinstance(o, Sgd):
        return torch.optim.SGD(parameters, lr=o.lr, momentum=o.momentum, weight_decay=o.weight_decay)
    assert isinstance(o, Adam), o  # the optimizer role's two kinds
    return torch.optim.Adam(parameters, lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)


def selected_losses(program: Any, settings: TrainSettings) -> list[ConstraintLoss]:
    """The train block's constraints, lowered."""
    wanted = {d.target.rsplit(".", 1)[-1] for d in settings.constraints}
    losses = [c for c in constraint_losses(program) if c.name in wanted]
    if not losses:
        raise CpvError(Diagnostic("E644", "the train block lists no constraints to train", None,
                                  "add `constraints = [imitation, ...]`"))
    return losses


def train(policy: PlanPolicy, model: GridModel, data: PairedDataset, settings: TrainSettings, seed: int = 0,
          steps: int | None = None, log: Callable[[int, dict[str, float]], None] | None = None,
          peak: float = 1.0, precision: str = "fp32") -> TrainResult:
    """Minimise the sum of the train block's constraints over the dataset's
    training split: `epochs` passes of one random step per pair (or `steps`
    batches), with the block's optimizer and precision."""
    torch.set_num_threads(1)  # small convolutions: threads cost more than they give on shared cores
    trainer = Trainer(policy, model, data, settings, seed, steps, peak, precision)
    t0 = time.perf_counter()
    losses = trainer.run(trainer.total, log)
    return TrainResult(trainer.total, time.perf_counter() - t0, losses)


class _SharedCalls:
    """The bank's embeddings, each call on the same input tensors computed once
    per batch: `g(ref.first, ref.last)` feeds both the policy and the pair loss,
    `g(episode.first, episode.last)` both the homomorphism and the pair loss."""

    def __init__(self, embeddings: nn.ModuleDict) -> None:
        self.embeddings = embeddings
        self.memo: dict[tuple[str, tuple[int, ...]], Tensor] = {}

    def __getitem__(self, name: str) -> Callable[[list[Tensor]], Tensor]:
        def call(args: list[Tensor]) -> Tensor:
            key = (name, tuple(id(a) for a in args))
            if key not in self.memo:  # float32 for the losses, also under bf16 autocast (a no-op otherwise)
                self.memo[key] = self.embeddings[name](args).float()
            return self.memo[key]
        return call


def objective(policy: PlanPolicy, losses: Sequence[ConstraintLoss], batch: Batch) -> tuple[Tensor, dict[str, float]]:
    """The summed constraint losses on one batch (the policy's logits are `action`)."""
    batch = dict(batch)
    embeddings: Any = _SharedCalls(policy.policy.embeddings)
    batch["action"] = policy(batch, embeddings=embeddings).float()
    terms = {c.name: c(lambda r: batch[r.text], embeddings) for c in losses}
    total = sum(terms.values(), start=torch.zeros(()))
    return total, {**{k: float(v.detach()) for k, v in terms.items()}, "total": float(total.detach())}


# ---- evaluation: Table 6.1 rollouts ---------------------------------------------------------
# An actor maps a batch of live episodes (their inputs, states and episode numbers) to actions.
Actor = Callable[[Batch, GridState, NDArray[np.int64]], NDArray[np.int64]]


@dataclass
class Episodes:
    """The episodes of one evaluation setting, ready to roll out in parallel."""

    tasks: list[tuple[Task, ...]]  # per episode, one task per reference
    ref_first: list[GridState]  # per reference slot: a batch over episodes
    ref_last: list[GridState]
    start: GridState  # the rollout worlds
    target: NDArray[np.int64]  # [E, K + 1]: the count changes to reproduce


def episodes(model: GridModel, setting: EvalSetting, n: int, seed: int, noise: float = 0.1,
             steps_per_skill: int = 80) -> Episodes:
    """References by the noisy expert (successful ones only), each in its own
    random world, and one fresh world per episode that has what all of an
    episode's tasks need."""
    rng = np.random.Generator(np.random.PCG64(seed))
    families = setting.parts if isinstance(setting, CompositionSetting) else (setting.family,)
    tasks: list[tuple[Task, ...]] = []
    worlds: list[GridState] = []
    firsts: list[list[GridState]] = [[] for _ in families]
    lasts: list[list[GridState]] = [[] for _ in families]
    target = np.zeros((n, model.n_kinds + 1), np.int64)
    for e in range(n):
        drawn = []
        for slot, fam in enumerate(families):
            while True:
                task = fam.draw(rng)
                ref = demonstrate(model, task, reset_state(model, [rng], min_counts(model, task)), rng, noise,
                                  steps_per_skill)
                if ref.success:
                    break
            drawn.append(task)
            firsts[slot].append(ref.states.take([0]))
            lasts[slot].append(ref.states.take([len(ref)]))
            target[e] += ref.states.counts[-1].astype(np.int64) - ref.states.counts[0]
        need = np.sum([min_counts(model, t) for t in drawn], axis=0)
        worlds.append(reset_state(model, [rng], need))
        tasks.append(tuple(drawn))
    target[:, 0] = 0
    return Episodes(tasks, [GridState.concat(f) for f in firsts], [GridState.concat(s) for s in lasts],
                    GridState.concat(worlds), target)


def rollout(model: GridModel, eps: Episodes, act: Actor, horizon: int, peak: float = 1.0) -> NDArray[np.bool_]:
    """Run every episode for up to `horizon` steps; an episode succeeds the
    first time its count changes equal its target (the references' multiset)."""
    s = eps.start.copy()
    start_counts = s.counts.astype(np.int64)
    first = frames(model, eps.start, peak)
    refs = {"ref.first.image": torch.stack([frames(model, f, peak) for f in eps.ref_first], dim=1),
            "ref.last.image": torch.stack([frames(model, f, peak) for f in eps.ref_last], dim=1)}
    if refs["ref.first.image"].shape[1] == 1:
        refs = {k: v[:, 0] for k, v in refs.items()}
    done = np.zeros(len(s), bool)
    for _ in range(horizon):
        live = np.flatnonzero(~done)
        if not len(live):
            break
        sub = s.take(live)
        batch = {"obs.image": frames(model, sub, peak), "episode.first.image": first[live],
                 **{k: v[live] for k, v in refs.items()}}
        step_batch(model, sub, act(batch, sub, live))
        s.put(live, sub)
        changes = s.counts[live].astype(np.int64) - start_counts[live]
        done[live] = (changes[:, 1:] == eps.target[live, 1:]).all(axis=1)
    return done


def policy_actor(policy: PlanPolicy, combine: str = "sum", sample: bool = True, seed: int = 0) -> Actor:
    """Actions from the policy's categorical: sampled, as the authors' test
    policy does (cdevin/cpv `composite_delta_policy.py`), or its most likely one."""
    gen = torch.Generator().manual_seed(seed)

    def act(batch: Batch, states: GridState, live: NDArray[np.int64]) -> NDArray[np.int64]:
        with torch.no_grad():
            logits = policy(batch, combine)
            if not sample:
                return logits.argmax(dim=-1).numpy().astype(np.int64)
            return torch.multinomial(torch.softmax(logits, dim=-1), 1, generator=gen)[:, 0].numpy().astype(np.int64)
    return act


class ExpertActor:
    """The planner, told each episode's tasks (all references' skills in
    order): what a policy that read the references perfectly would do."""

    def __init__(self, model: GridModel, eps: Episodes) -> None:
        self.model = model
        self.tasks = [sum(t, ()) for t in eps.tasks]
        self.experts = [Expert(model, t) for t in self.tasks]
        self.done = [0] * len(self.tasks)
        self.start = [eps.start.counts[e].copy() for e in range(len(self.tasks))]

    def __call__(self, batch: Batch, states: GridState, live: NDArray[np.int64]) -> NDArray[np.int64]:
        out = []
        for j, e in enumerate(live):
            self.done[e], self.start[e] = progress(self.tasks[e], self.model.kinds, self.done[e], self.start[e],
                                                   states.counts[j])
            a = self.experts[e].act(states.take([j]), min(self.done[e], len(self.tasks[e]) - 1))
            a = PICKUP if a is None else a  # no plan: stand still
            self.experts[e].executed(a)
            out.append(a)
        return np.array(out, np.int64)


def success_rate(model: GridModel, setting: EvalSetting, act: Actor, episodes_n: int | None = None,
                 seed: int = 0, peak: float = 1.0) -> float:
    """Percentage of successful episodes of one Table 6.1 setting."""
    n = episodes_n or setting.episodes
    eps = episodes(model, setting, n, seed)
    return 100.0 * float(rollout(model, eps, act, setting.horizon, peak).mean())


__all__ = ["CompositionSetting", "ExpertActor", "PlanPolicy", "SequenceSetting", "Trainer", "episodes", "frames", "image_peak",
           "objective", "policy_actor", "rollout", "selected_losses", "success_rate", "train", "train_settings",
           "training_batch"]
