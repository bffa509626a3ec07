"""Pure values: colours and placement distributions."""

from __future__ import annotations

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Interval, Probability


@register("value", "rgba", positional=("r", "g", "b", "a"))
class Rgba(Params):
    """A colour with alpha, components in [0, 1]."""

    r: Probability
    g: Probability
    b: Probability
    a: Probability = 1.0


@register("value", "rgb", positional=("r", "g", "b"))
class Rgb(Params):
    """An opaque colour, components in [0, 1]."""

    r: Probability
    g: Probability
    b: Probability


@register("value", "uniform")
class Uniform(Params):
    """Place an element uniformly at random in a box (seeded per episode)."""

    x: Interval = (0.0, 0.0)
    y: Interval = (0.0, 0.0)
    z: Interval = (0.0, 0.0)
    min_separation: float = 0.0


@register("value", "fixed", positional=("x", "y", "z"))
class Fixed(Params):
    """Place an element at a fixed position."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
