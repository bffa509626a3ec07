"""Observation sources and cost terms (§3.3.1)."""

from __future__ import annotations

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Decl, Role


@register("observation", "joint_positions")
class JointPositions(Params):
    """The robot's joint angles."""


@register("observation", "joint_velocities")
class JointVelocities(Params):
    """The robot's joint velocities."""


@register("observation", "fingertip_position")
class FingertipPosition(Params):
    """World position of the robot's fingertip site."""


@register("observation", "fingertip_velocity")
class FingertipVelocity(Params):
    """World velocity of the robot's fingertip site."""


@register("observation", "image", positional=("camera",))
class Image(Params):
    """An RGB image from a declared camera."""

    camera: Decl("camera")


@register("observation", "target_position")
class TargetPosition(Params):
    """World position of the current task's target element."""


@register("observation", "object_positions", positional=("elements",))
class ObjectPositions(Params):
    """World positions of the listed elements, concatenated."""

    elements: list[Decl("element")]


@register("cost", "distance", positional=("a", "b"))
class Distance(Params):
    """Euclidean distance between two observed points."""

    a: Role("observation")
    b: Role("observation")


@register("cost", "torque_squared")
class TorqueSquared(Params):
    """Sum of squared actuator commands."""
