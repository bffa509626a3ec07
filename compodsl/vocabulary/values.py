# mypy: disable-error-code="valid-type"
"""Pure values: colours, placement distributions, regions, and the functions
of embedding arithmetic (`dot`, `cosine`). Lengths in metres."""

from __future__ import annotations

from typing import Annotated

from pydantic import AfterValidator, Field

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Decl, Expr, Interval, Positive, Probability, Vec2


def _positive_sizes(v: tuple[float, float]) -> tuple[float, float]:
    if min(v) <= 0:
        raise ValueError(f"expected positive sizes, found {list(v)}")
    return v


@register("value", "rgba", positional=("r", "g", "b", "a"))
class Rgba(Params):
    """A colour with alpha, components in [0, 1] (§3.4.3's block colours)."""

    r: Probability
    g: Probability
    b: Probability
    a: Probability = 1.0


@register("value", "rgb", positional=("r", "g", "b"))
class Rgb(Params):
    """An opaque colour, components in [0, 1] (§6.4.1's sprite colours)."""

    r: Probability
    g: Probability
    b: Probability


@register("value", "uniform")
class Uniform(Params):
    """Place an element uniformly at random in a box (x, y, z ranges in metres),
    seeded per episode (§3.4.3: blocks at random positions); elements of one
    scene keep `min_separation` metres apart."""

    x: Interval = (0.0, 0.0)
    y: Interval = (0.0, 0.0)
    z: Interval = (0.0, 0.0)
    min_separation: float = Field(default=0.0, ge=0)


@register("value", "fixed", positional=("x", "y", "z"))
class Fixed(Params):
    """Place an element at a fixed position (metres), e.g. the bin of App. A.2."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@register("value", "drop", positional=("into",))
class Drop(Params):
    """Drop objects at random poses from `height` metres above a declared
    container (tray, box) so they may bounce onto each other (App. A.2)."""

    into: Decl("element")
    height: Positive = 0.25
    margin: float = Field(default=0.05, ge=0)


@register("value", "region")
class Region(Params):
    """An axis-aligned rectangle on the table: `center` (x, y) and `size`
    (width, depth) in metres (a place or goal region, §6.4.2)."""

    center: Vec2 = (0.0, 0.0)
    size: Annotated[Vec2, AfterValidator(_positive_sizes)] = (0.1, 0.1)


@register("value", "corners")
class Corners(Params):
    """The four corner squares of the workspace, each `size` metres on a side
    (§6.4.2: PlaceInCorner); a point is in the region if it is in any corner."""

    size: Positive = 0.1


@register("value", "dot", positional=("a", "b"))
class Dot(Params):
    """Dot product of two embeddings; on a spatial map it is taken per cell,
    giving a heatmap (§5.5.1: `phi_o(o) · phi_s,spatial(s_pre)`)."""

    a: Expr
    b: Expr


@register("value", "cosine", positional=("a", "b"))
class Cosine(Params):
    """Cosine similarity of two embeddings (§5.5.3: the wrist-camera check)."""

    a: Expr
    b: Expr


@register("value", "norm", positional=("of",))
class Norm(Params):
    """The L2 norm of an embedding, a scalar (§5.3: the λ‖a‖² regulariser)."""

    of: Expr


@register("value", "argmax", positional=("of",))
class Argmax(Params):
    """The (row, column) of a heatmap's maximum, in image coordinates (§5.5.1)."""

    of: Expr
