# mypy: disable-error-code="valid-type"
"""Metrics, baselines and evaluation cases (the `evaluate` block's parts).

The task-sequence cases `sequence(tasks, horizon = h)` ("n skills") and
`compose([a, b], horizon = h)` ("a + b") are registered with the crafting
kinds in `grid` and serve every task-sequence spec."""

from __future__ import annotations

from typing import Literal

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Decl, Expr, PositiveInt


# ---- metrics ---------------------------------------------------------------------
@register("metric", "final_distance")
class FinalDistance(Params):
    """Mean fingertip-to-target distance over the last `last` steps, metres
    (Table 3.1)."""

    last: PositiveInt = 5


@register("metric", "object_distance")
class ObjectDistance(Params):
    """Mean distance of the task's object to its goal over the last `last`
    steps, metres (Table 3.2: block to goal)."""

    last: PositiveInt = 5


@register("metric", "success")
class Success(Params):
    """Fraction of episodes the task (or every skill of it) succeeded, in %
    (Tables 6.1, 6.2; §4.5.5)."""


@register("metric", "learning_curve")
class LearningCurve(Params):
    """Mean episode cost (or `success`) every `every` environment steps
    during training (Fig 3.7)."""

    of: Literal["cost", "success"] = "cost"
    every: PositiveInt = 2048


@register("metric", "retrieval")
class Retrieval(Params):
    """Retrieval accuracy, % (Table 5.1): `phi_s(pre) - phi_s(post)`'s
    nearest outcome embedding shows the grasped object."""

    k: PositiveInt = 1


@register("metric", "localisation")
class Localisation(Params):
    """Localisation accuracy, % (Table 5.1): the argmax of `heatmap` (e.g. a
    `let` of `dot(phi_o(...), phi_s.spatial(...))`) lies on the queried object."""

    heatmap: Expr


@register("metric", "grasp_success")
class GraspSuccess(Params):
    """Instance grasping success, % of grasps that picked up the commanded
    object (Table 5.2; `instance = false`: any object)."""

    instance: bool = True


# ---- baselines -------------------------------------------------------------------
@register("baseline", "random")
class RandomNetwork(Params):
    """The same architecture with untrained (random) weights (Table 3.1)."""


@register("baseline", "wrong", positional=("value",))
class WrongModule(Params):
    """Swap one DoV's module for another value's: `wrong(task.red)` (Table 3.1)."""

    value: Decl("dov")


@register("baseline", "no_vision")
class NoVision(Params):
    """The policy trained with its visual inputs zeroed: it acts on the
    average object position seen in training (§4.5.2, §4.5.5: 11%)."""


@register("baseline", "raw_pixels")
class RawPixels(Params):
    """A policy learned from raw pixels with a spatial-softmax network instead
    of attention slots (§4.5.2, Levine et al.)."""


@register("baseline", "indiscriminate")
class Indiscriminate(Params):
    """Indiscriminate grasping: grasp any object regardless of the goal
    (Table 5.2, row 1)."""

