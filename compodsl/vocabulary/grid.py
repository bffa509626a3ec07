# mypy: disable-error-code="valid-type"
"""Crafting-world kinds (thesis §6.4.1): the grid, its objects and agent,
transition rules, the count predicate of skills, the Chapter 6 expert, and
the task-sequence evaluation cases ("n skills", "a + b").

Everything the crafting world does is declared with these kinds; the grid
backend (`backends/compodsl_grid`) compiles them into lookup tables, so a new
object or rule is a spec edit, never a code change.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, Field, model_validator

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Color, Decl, Interval, Positive, PositiveInt, Probability

SPRITE_PIXELS = 9  # a cell is drawn as a 3x3 sprite; each kind colours one of its pixels


def _whole_range(v: tuple[float, float]) -> tuple[int, int]:
    if any(float(x) != int(x) or x < 0 for x in v):
        raise ValueError(f"expected a range of whole numbers such as `15..24`, found {v[0]}..{v[1]}")
    return (int(v[0]), int(v[1]))


CountRange = Annotated[Interval, AfterValidator(_whole_range)]


@register("element", "grid_world")
class GridWorld(Params):
    """A `rows` x `cols` crafting grid drawn with `cell`-pixel cells and one
    status row below (hunger, holding). `objects` is how many objects a reset
    places; `rules` are the transitions that fire when the agent enters a cell.
    With `reachable`, a reset redraws the layout until the agent could walk
    to every object (or next to it, for blocking ones) with an empty hand, so
    no tool starts walled in by trees and rocks."""

    rows: PositiveInt = 10
    cols: PositiveInt = 10
    cell: int = Field(default=3, ge=3, le=64)
    objects: CountRange = (15, 24)
    rules: list[Decl("rule")] = []
    hunger: Probability = 1.0
    reachable: bool = True

    @property
    def height(self) -> int:
        """Image rows: the grid and its status row."""
        return (self.rows + 1) * self.cell

    @property
    def width(self) -> int:
        return self.cols * self.cell


@register("element", "grid_object")
class GridObject(Params):
    """A kind of object in a crafting grid. `pickable` objects can be carried
    (one at a time); `blocking` ones stop the agent unless a rule fires on them.
    A reset places at least `min_count` of each kind and draws the remaining
    objects in proportion to `weight`."""

    color: Color
    pixel: int = Field(ge=0, lt=SPRITE_PIXELS)
    pickable: bool = False
    blocking: bool = False
    weight: float = Field(default=0.0, ge=0.0)
    min_count: int = Field(default=1, ge=0)


@register("element", "grid_agent")
class GridAgent(Params):
    """The crafting agent: moves up, down, left, right; picks up; drops."""

    color: Color
    pixel: int = Field(default=0, ge=0, lt=SPRITE_PIXELS)


@register("settings", "rule:settings")
class RuleSettings(Params):
    """A transition: when the agent moves into a cell holding `enter` (and is
    holding `holding`, if given), the object `becomes` another kind or is
    removed (`removes = true`), and `hunger` is set if given."""

    enter: Decl("element")
    holding: Decl("element") | None = None
    becomes: Decl("element") | None = None
    removes: bool = False
    hunger: Probability | None = None

    @model_validator(mode="after")
    def _one_effect(self) -> RuleSettings:
        if self.becomes is not None and self.removes:
            raise ValueError("a rule either `becomes` another object or `removes` it, not both")
        if self.becomes is None and not self.removes and self.hunger is None:
            raise ValueError("a rule needs an effect: `becomes = ...`, `removes = true` or `hunger = ...`")
        return self


@register("predicate", "count", positional=("object",))
class Count(Params):
    """How many `object`s the world holds (carried ones included); a skill's
    success test compares it with its value when the skill began."""

    object: Decl("element")


@register("observation", "grid_image", positional=("world",))
class GridImage(Params):
    """The top-down RGB image of a crafting grid with its status row; the
    networks read pixel values in [0, `peak`] (255: the authors' loader,
    cdevin/cpv `composite_dataset.py`, feeds the bytes unscaled)."""

    world: Decl("element")
    peak: Positive = 1.0


@register("expert", "grid_planner")
class GridPlanner(Params):
    """Shortest-path crafting expert (§6.5): per skill, drop the held item,
    fetch the tool, go to the target; `noise` is the share of random actions;
    a demonstration is kept only when successful. The train block's `tasks`
    says which family it demonstrates."""

    noise: Probability = 0.1
    steps_per_skill: PositiveInt = 80


@register("case", "sequence", positional=("tasks",))
class SequenceCase(Params):
    """Evaluation setting "n skills": references drawn from one task family."""

    tasks: Decl("tasks")
    horizon: PositiveInt
    episodes: PositiveInt = 100


def _two_or_more(v: list[object]) -> list[object]:
    if len(v) < 2:
        raise ValueError(f"a composition adds at least two references, found {len(v)}")
    return v


@register("case", "compose", positional=("parts",))
class ComposeCase(Params):
    """Evaluation setting "a + b": one reference per family in `parts`, each in
    its own world; the policy must do all of them. `combine = "sum"` conditions
    it on the sum of the references' plan vectors; `"mean"` averages their
    frames instead, for models without a plan vector (Table 6.1's Naive)."""

    parts: Annotated[list[Decl("tasks")], AfterValidator(_two_or_more)]
    horizon: PositiveInt
    episodes: PositiveInt = 100
    combine: Literal["sum", "mean"] = "sum"
