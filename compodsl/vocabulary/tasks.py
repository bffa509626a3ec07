# mypy: disable-error-code="valid-type"
"""Task kinds: what a world asks the robot to do (values of a task DoV).

Every task may name its own `scene`, which replaces the universe's for the
worlds with this task (§3.4.5: the reach, push and peg tasks each bring
their own objects). Objects are named by a declared element, or by a DoV
whose values are elements (then the world's value of that DoV is meant).
Lengths in metres.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Calls, Decl, Positive, Thing


class TaskParams(Params):
    """Fields every task kind takes."""

    scene: Decl("scene") | None = None


@register("task", "reach", positional=("target",))
class Reach(TaskParams):
    """Bring the fingertip to `target`, within `tolerance` metres (§3.4.3)."""

    target: Thing
    tolerance: Positive = 0.1


@register("task", "push", positional=("block", "goal"))
class Push(TaskParams):
    """Push the free `block` onto the `goal` marker, within `tolerance` metres
    (§3.4.4, §3.4.5: the white block to the red goal)."""

    block: Thing
    goal: Thing
    tolerance: Positive = 0.1


@register("task", "slide", positional=("drawer",))
class Slide(TaskParams):
    """Slide a `drawer` along its axis by `distance` metres (§3.4.4, Fig 3.6):
    `pull` moves it towards the robot's base (opening it), `push` away from it
    (closing it). The drawer element says whether the slide is horizontal or
    vertical."""

    drawer: Thing
    direction: Literal["pull", "push"] = "pull"
    distance: Positive = 0.3
    tolerance: Positive = 0.05


@register("task", "insert", positional=("peg", "hole"))
class Insert(TaskParams):
    """Insert the fingertip `peg` into `hole` to `depth` metres (§3.4.5)."""

    peg: Thing
    hole: Thing
    depth: Positive = 0.05
    tolerance: Positive = 0.02


@register("task", "pour", positional=("into",))
class Pour(TaskParams):
    """Bring the `held` container (spawned in the gripper) above `into` (a
    mug) at `height` metres and tilt it by `tilt` degrees (§4.5.2). Success:
    the spout ends within `tolerance` metres of the mug's axis while tilted."""

    into: Thing
    held: Thing | None = None
    height: Positive = 0.15
    tilt: float = Field(default=100.0, gt=0, le=180)
    tolerance: Positive = 0.04


@register("task", "sweep", positional=("object", "into"))
class Sweep(TaskParams):
    """Sweep `object` (the orange) into `into` (the dustpan) (§4.5.5).
    Success: the object ends on the dustpan's plate."""

    object: Thing
    into: Thing
    tolerance: Positive = 0.02


@register("task", "grasp")
class Grasp(TaskParams):
    """Grasp from `objects` (a declared object set) and lift by `lift` metres
    (§5.4). `instance`: grasp the object shown in a goal image (success only if
    it is the one); `any`: indiscriminate grasping (any object counts)."""

    objects: Thing
    goal: Literal["instance", "any"] = "instance"
    lift: Positive = 0.1


@register("task", "pick_place", positional=("object", "to"))
class PickPlace(TaskParams):
    """Pick `object` up and place it in region `to` (a `region(...)`,
    `corners(...)` or a container element) (§6.4.2)."""

    object: Thing
    to: Calls("region", "corners") | Thing


@register("task", "imitate", positional=("tasks",))
class Imitate(TaskParams):
    """One-shot imitation (§6.3): each episode samples a task from the family
    `tasks`, shows a reference trajectory of it performed in another random
    world (`reference = "other_world"`) and asks the agent to reproduce its
    effects; success means every skill of the task is done."""

    tasks: Decl("tasks")
    reference: Literal["other_world", "same_world"] = "other_world"
