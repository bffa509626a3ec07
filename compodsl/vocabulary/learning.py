"""Experts, training methods, optimisers, metrics and baselines."""

from __future__ import annotations

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Decl, Positive, PositiveInt, Probability


@register("expert", "reach_osc")
class ReachOsc(Params):
    """Operational-space reach controller (damped least squares)."""

    gain: Positive = 8.0
    damping: Positive = 0.05


@register("method", "supervised")
class Supervised(Params):
    """Regress all training worlds jointly onto the expert, with DAgger rounds."""

    dagger: int = 0
    noise: Probability = 0.0


@register("optimizer", "adam")
class Adam(Params):
    lr: Positive = 1e-3
    weight_decay: float = 0.0


@register("metric", "final_distance")
class FinalDistance(Params):
    """Mean fingertip-to-target distance over the last `last` steps."""

    last: PositiveInt = 5


@register("baseline", "random")
class RandomNetwork(Params):
    """The same architecture with untrained (random) weights."""


@register("baseline", "wrong", positional=("value",))
class WrongModule(Params):
    """Swap one DoV's module for another value's: `wrong(task.red)`."""

    value: Decl("dov")
