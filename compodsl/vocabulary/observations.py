# mypy: disable-error-code="valid-type"
"""Observation sources and cost terms (§3.3.1).

An observation field is declared intrinsic (about the robot) or extrinsic
(about the task) where it is used; the sources below say what is read.
Positions are world coordinates in metres, velocities in m/s, joint angles
in radians (what the simulators report).
"""

from __future__ import annotations

from pydantic import Field

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Decl, PositiveInt, Role, Thing


# ---- the robot ---------------------------------------------------------------
@register("observation", "joint_positions")
class JointPositions(Params):
    """The robot's joint angles, radians (§3.4.3: part of the robot state);
    one number per joint."""


@register("observation", "joint_velocities")
class JointVelocities(Params):
    """The robot's joint velocities, rad/s (§3.4.3); one number per joint."""


@register("observation", "fingertip_position")
class FingertipPosition(Params):
    """World (x, y, z) of the robot's fingertip (end-effector) site (§3.4.2:
    given to the task module in every world); 3 numbers."""


@register("observation", "fingertip_velocity")
class FingertipVelocity(Params):
    """World velocity of the robot's fingertip site, m/s; 3 numbers (§3.4.3:
    the task module's fingertip state)."""


@register("observation", "gripper_state")
class GripperState(Params):
    """The gripper's opening in [0, 1] and whether it holds something (0 or 1)
    (§5.4: the indiscriminate success signal `r_any`, read from a gripper
    that did not close fully); 2 numbers."""


# ---- the task and its objects ----------------------------------------------------
@register("observation", "target_position")
class TargetPosition(Params):
    """World (x, y, z) of the current task's goal: the reach target, the push
    goal, the drawer's goal position, the hole (§3.4.4: target coordinates);
    3 numbers."""


@register("observation", "object_position", positional=("object",))
class ObjectPosition(Params):
    """World (x, y, z) of `object`, or of the current task's manipulated
    object (the block, the drawer handle) when none is named; 3 numbers
    (§3.4.4: inputs are coordinates, not images)."""

    object: Thing | None = None


@register("observation", "object_positions", positional=("elements",))
class ObjectPositions(Params):
    """World (x, y, z) of the listed elements, concatenated in order (§6.4.2:
    the 18-d state of 4 cubes, the box and the lid); 3 numbers per element."""

    elements: list[Thing] = Field(min_length=1)


# ---- cameras ---------------------------------------------------------------------
@register("observation", "image", positional=("camera",))
class Image(Params):
    """An RGB image from a declared camera, height x width x 3 in [0, 1]
    (§3.4.3: 80 wide, 64 high)."""

    camera: Decl("camera")


@register("observation", "segmentation", positional=("camera",))
class Segmentation(Params):
    """Per-pixel element ids rendered by a declared camera (simulator ground
    truth; the source of instance proposals in §4.3.1); height x width,
    -1 where no element is seen."""

    camera: Decl("camera")


@register("observation", "instance_boxes", positional=("camera",))
class InstanceBoxes(Params):
    """Bounding boxes (x0, y0, x1, y1, normalised to [0, 1]) of the objects
    visible to `camera`, from the simulator's segmentation, up to `max` boxes,
    padded with empty boxes (§4.3.1); `max` x 4 numbers."""

    camera: Decl("camera")
    max: PositiveInt = 60


@register("observation", "outcome_image", positional=("camera",))
class OutcomeImage(Params):
    """The grasped object held up to `camera` after a grasp (§5.3: the outcome
    image `o` of a grasp triple); blank when nothing was grasped. Height x
    width x 3 like `image(camera)`."""

    camera: Decl("camera")


@register("observation", "goal_image", positional=("camera",))
class GoalImage(Params):
    """The outcome image of the episode's goal object, drawn from the goal set
    of earlier grasps (§5.4, Algorithm 2: the goal `g` of instance grasping);
    height x width x 3 like `image(camera)`."""

    camera: Decl("camera")


# ---- cost terms ------------------------------------------------------------------
@register("cost", "distance", positional=("a", "b"))
class Distance(Params):
    """Euclidean distance between two observed points, metres (§3.4.3:
    fingertip to target)."""

    a: Role("observation")
    b: Role("observation")


@register("cost", "torque_squared")
class TorqueSquared(Params):
    """Sum of squared actuator commands (§3.4.3: weight 0.1)."""


@register("cost", "task_distance")
class TaskDistance(Params):
    """The task's own error in metres: fingertip to reach target, block to
    goal, drawer to its goal position, peg tip to hole bottom (§3.4.4: the
    cost without shaping)."""


@register("cost", "shaping", positional=("term",))
class Shaping(Params):
    """A shaping term: counted only where the training method asks for shaping
    (§3.4.4, Fig 3.7: `shaping(distance(fingertip_position(), object_position()))`
    draws the gripper to the drawer)."""

    term: Role("cost")
    weight: float = Field(default=1.0, gt=0)
