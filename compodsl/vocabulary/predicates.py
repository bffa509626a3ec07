# mypy: disable-error-code="valid-type"
"""Success predicates of skills (§6.4): declarative tests on the world state.

A skill's `success` lists predicates joined by `and`; a predicate followed
by `increases` / `decreases` / `unchanged` compares its value at the end of
the skill with its value at the start (the crafting skills' count changes),
otherwise it must hold at the end. `count(object)` (the crafting
skills' object counts) is registered with the crafting kinds in `grid`. Objects are declared elements, DoVs of
elements, or the skill's parameters.
"""

from __future__ import annotations

from pydantic import Field

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Calls, Thing


@register("predicate", "in_region", positional=("object", "region"))
class InRegion(Params):
    """`object`'s centre lies in `region`: a `region(...)`, `corners(...)`, or
    inside a container element such as a box (§6.4.2)."""

    object: Thing
    region: Calls("region", "corners") | Thing


@register("predicate", "stacked_on", positional=("top", "bottom"))
class StackedOn(Params):
    """`top` rests on `bottom` (§6.4.2: Stack; a lid closing its box): within
    `tolerance` metres horizontally, and touching."""

    top: Thing
    bottom: Thing
    tolerance: float = Field(default=0.02, gt=0)


@register("predicate", "grasped", positional=("object",))
class Grasped(Params):
    """The gripper holds `object` (§5.4: instance grasping success)."""

    object: Thing
