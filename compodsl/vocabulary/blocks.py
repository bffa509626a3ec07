# mypy: disable-error-code="valid-type"
"""Block schemas: which settings each kind of block accepts.

A block's settings (`name = value` inside `scene`, `universe`, `attention`,
`skill`, `tasks`, `train`, `evaluate`) are validated against the
kind `"<block>:settings"` (`rule:settings`, the crafting world's, lives
in `grid`); a `budget` inside `train` / `evaluate` overrides
some of that block's settings and is checked against the same schema.
Times in seconds, lengths in metres.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, ValidationInfo, field_validator

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Calls, Decl, Path, Positive, PositiveInt, Probability, Role


@register("settings", "scene:settings")
class SceneSettings(Params):
    """A scene (§3.4): its members plus physics. `gravity` is the z
    acceleration in m/s² (0 for the planar arms of §3.4.3), `timestep` the
    physics step in seconds, `substeps` physics steps per control step."""

    gravity: float = -9.81
    timestep: Positive = 0.01
    substeps: PositiveInt = 1


@register("settings", "universe:settings")
class UniverseSettings(Params):
    """A universe (§3.3): what every world shares. `scene` (a task may bring
    its own), `observe` the observation groups, `cost` the decomposed cost,
    `horizon` steps of `control_dt` seconds, an optional `split` rule.
    `robot` / `task` give the world's robot or task when no DoV varies it.
    `conditions = N`: every episode starts from one of N fixed layouts of its
    scene, drawn once from the placements and the same in every world that
    shares the scene; test position i is layout i. This is how guided policy
    search, which the thesis trains with (§3.4.1), sets its tasks: local
    controllers "from individual initial states", trained and tested on the
    same few layouts. Without it every episode draws a fresh layout."""

    scene: Decl("scene") | None = None
    observe: list[Decl("observation")] | Decl("observation")
    cost: Decl("cost") | None = None
    horizon: PositiveInt = 100
    control_dt: Positive = 0.05
    conditions: PositiveInt | None = None
    split: Role("split") | None = None
    robot: Decl("robot") | None = None
    task: Role("task") | None = None


@register("settings", "attention:settings")
class AttentionSettings(Params):
    """Attention slots (§4.3): `slots` = K task-specific vectors W ∈ R^{K×D}
    over the `proposals`, each described by `features` (an embedding declared
    in a spec, or a fixed featurizer); `init` starts W from an example;
    `entropy` regularises the soft attention; `test = "argmax"` attends to
    one proposal at test time (§4.3.2); `position` is what a slot reports,
    the attended `box` g(o_i) = (x0, y0, x1, y1) or its `center` (x, y)."""

    slots: int = Field(default=1, ge=1, le=16)
    proposals: Role("proposals")
    features: Decl("embedding") | Role("featurizer")
    init: Calls("example") | list[Calls("example")] | None = None
    entropy: Calls("attention_entropy") | None = None
    test: Literal["argmax", "soft"] = "argmax"
    position: Literal["box", "center"] = "box"

    @field_validator("init")
    @classmethod
    def _one_init_per_slot(cls, v: object, info: ValidationInfo) -> object:
        slots = info.data.get("slots", 1)
        if isinstance(v, list) and len(v) != slots:
            raise ValueError(f"expected one example per slot ({slots}), found {len(v)}")
        return v


@register("settings", "skill:settings")
class SkillSettings(Params):
    """A skill (§6.4): how it is demonstrated and how long it may take
    (steps). Its `success` predicates are written after the settings."""

    expert: Role("expert") | None = None
    horizon: PositiveInt | None = None


@register("settings", "tasks:settings")
class TasksSettings(Params):
    """A task family (§6.4): `ordered = false` counts tasks as multisets of
    skills (§6.4.1: 125 tasks, 780 orderings); `holdout` skill sequences
    are never trained."""

    ordered: bool = True
    demos_per_task: PositiveInt | None = None


@register("settings", "train:settings")
class TrainSettings(Params):
    """A training run of one `universe` (default: the file's only one);
    §3.3.3 trains every training world jointly.

    `expert` (one, or a list: per world the first that handles its task),
    `method`, `optimizer`, `batch` samples per world, `demos` expert episodes
    per world, `epochs`, `updates` (optimiser steps of a supervised run in
    all, split over its rounds like `epochs` and capping them: a wall-time
    budget for compute-bound image modules), `precision` of the training
    forward pass (`"bf16"`: bfloat16 autocast, weights and optimiser in
    float32; `"auto"`: bf16 where the CPU multiplies bf16 natively (AMX or
    AVX-512 BF16), fp32 elsewhere, where emulated bf16 is several times
    slower than fp32), `steps` (environment steps, RL methods), `episodes`
    (collected episodes, e.g. grasps), a `validation` fraction with early
    stopping after `patience` epochs, `worlds` trained (`"train"`,
    `"holdout"`, `"all"` or a list of world names), `tasks` drawn by
    task-sequence methods, extra `losses` of the objective, `constraints`
    added as losses, `freeze` (attention slots, embeddings, module outputs)
    kept fixed, `after` = train blocks (by name) whose trained parts this one
    starts from, `seeds` one run each."""

    universe: Decl("universe") | None = None
    expert: Role("expert") | list[Role("expert")] | None = None
    method: Role("method") | None = None
    optimizer: Role("optimizer") | None = None
    batch: PositiveInt = 25
    demos: PositiveInt = 10
    epochs: PositiveInt = 100
    updates: PositiveInt | None = None
    precision: Literal["fp32", "bf16", "auto"] = "fp32"
    steps: PositiveInt | None = None
    episodes: PositiveInt | None = None
    validation: Probability = 0.0
    patience: PositiveInt | None = None
    worlds: Literal["train", "holdout", "all"] | list[str] = "train"
    tasks: Decl("tasks") | None = None
    constraints: list[Decl("constraint")] = []
    losses: list[Role("loss")] = []
    freeze: list[Path] = []
    after: list[str] = []
    seeds: list[int] = [0]

    def no_effect(self) -> dict[str, str]:
        if self.method is None or self.method.fn != "cpv":
            return {}
        # what a task-sequence run (compodsl.runtime.sequence_run) does instead of each
        return {"updates": "a plan-vector model trains `epochs` passes (or `steps` batches), without rounds",
                "patience": "a plan-vector model trains its whole budget, without early stopping",
                "episodes": "a plan-vector model learns from `demos` paired demonstrations",
                "worlds": "a plan-vector model trains on the `tasks` family, in random worlds",
                "losses": "a plan-vector model trains its `constraints`; write behavioural cloning as "
                          "`constraint imitation: action ~ demo.action loss behavioural_cloning()`",
                "freeze": "a plan-vector model trains every module",
                "after": "a plan-vector model trains from its initial weights",
                "seeds": "a task-sequence run trains one model per seed of its `evaluate` block"}


@register("settings", "evaluate:settings")
class EvaluateSettings(Params):
    """An evaluation (Tables 3.1–6.2): `metric`(s) on `worlds`, against `baselines`, over
    `positions` seeded test positions x `episodes`, for each seed; `runs` =
    the train blocks whose results are evaluated (default: all);
    `tasks` the family references are drawn from; `cases` are written as
    `case name = ...` lines."""

    universe: Decl("universe") | None = None
    metric: Role("metric") | list[Role("metric")] | None = None
    baselines: list[Role("baseline")] = []
    worlds: Literal["train", "holdout", "all"] | list[str] = "all"
    positions: PositiveInt = 4
    episodes: PositiveInt = 1
    seeds: list[int] = [0]
    runs: list[str] = []
    tasks: Decl("tasks") | None = None


@register("split", "hold_out_value")
class HoldOutValue(Params):
    """Hold out every world with `dov = value` except the first `keep` of them
    (§3.3: a split rule instead of a list)."""

    dov: Decl("dov")
    value: str
    keep: int = Field(default=0, ge=0)
