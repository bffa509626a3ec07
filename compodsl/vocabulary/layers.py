"""Layer kinds usable in module pipelines (lowered to torch in `compodsl.lower`)."""

from __future__ import annotations

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Path, PositiveInt, Probability


@register("layer", "dense", positional=("units",))
class Dense(Params):
    units: PositiveInt


@register("layer", "conv", positional=("channels", "kernel"))
class Conv(Params):
    channels: PositiveInt
    kernel: tuple[int, int] = (3, 3)
    stride: PositiveInt = 1


@register("layer", "relu")
class Relu(Params):
    pass


@register("layer", "spatial_softmax")
class SpatialSoftmax(Params):
    """Feature points: the expected (x, y) of each channel's softmax (§3.4.3)."""


@register("layer", "concat", positional=("other",))
class Concat(Params):
    other: Path


@register("layer", "bottleneck", positional=("units",))
class Bottleneck(Params):
    """A narrow interface between modules, with dropout (§3.3.4)."""

    units: PositiveInt
    dropout: Probability = 0.0


@register("layer", "action")
class Action(Params):
    """Linear head sized to the world's action space."""
