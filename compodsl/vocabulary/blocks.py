"""Block schemas: which settings each kind of block accepts."""

from __future__ import annotations

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Decl, Positive, PositiveInt, Role


@register("settings", "scene:settings")
class SceneSettings(Params):
    gravity: float = -9.81
    timestep: Positive = 0.01


@register("settings", "universe:settings")
class UniverseSettings(Params):
    scene: Decl("scene")
    observe: list[Decl("observation")] | Decl("observation")
    cost: Decl("cost") | None = None
    horizon: PositiveInt = 100
    control_dt: Positive = 0.05
    split: Role("split") | None = None


@register("settings", "train:settings")
class TrainSettings(Params):
    expert: Role("expert") | None = None
    method: Role("method") | None = None
    optimizer: Role("optimizer") | None = None
    batch: PositiveInt = 25
    demos: PositiveInt = 10
    epochs: PositiveInt = 100
    universe: Decl("universe") | None = None


@register("settings", "evaluate:settings")
class EvaluateSettings(Params):
    metric: Role("metric") | list[Role("metric")] | None = None
    baselines: list[Role("baseline")] = []
    positions: PositiveInt = 4
    episodes: PositiveInt = 1
    seeds: list[int] = [0]


@register("split", "hold_out_value")
class HoldOutValue(Params):
    """Hold out every world with `dov = value` except the first `keep` of them."""

    dov: Decl("dov")
    value: str
    keep: int = 0
