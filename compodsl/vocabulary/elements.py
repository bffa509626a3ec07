"""Scene element kinds: robots, objects, cameras, lights.

Physics for each kind comes with the backends (`backends/`); here is what a
spec may say about it.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, Field

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Color, Positive, Role, Vec2, Vec3


def _links(v: list[float]) -> list[float]:
    if not 1 <= len(v) <= 12:
        raise ValueError(f"a planar arm has 1 to 12 links, found {len(v)}")
    if any(x <= 0 for x in v):
        raise ValueError("link lengths must be positive")
    return v


@register("robot", "planar_arm")
class PlanarArm(Params):
    """An N-link planar arm on hinge joints with a fingertip site (§3.4.3)."""

    links: Annotated[list[float], AfterValidator(_links)]
    torque_limit: Positive = 2.0
    control: Literal["torque", "position"] = "torque"
    damping: float = 0.0
    link_radius: Positive = 0.04
    joint_range: float = 180.0  # degrees either side of zero
    base: Vec3 = (0.0, 0.0, 0.0)
    color: Color = (0.7, 0.7, 0.7, 1.0)


@register("element", "floor")
class Floor(Params):
    """A flat ground plane."""

    size: Vec2 = (4.0, 4.0)
    color: Color = (0.9, 0.9, 0.9, 1.0)


@register("element", "block")
class Block(Params):
    """A cube or box; fixed unless `free = true` (then pushable)."""

    size: Positive | Vec3 = 0.2
    color: Color = (0.5, 0.5, 0.5, 1.0)
    place: Role("value") | Vec3 | None = None
    free: bool = False
    mass: Positive = 1.0
    friction: Positive = 1.0


@register("element", "target")
class Target(Params):
    """A visual-only marker (no collision), e.g. a goal square."""

    size: Positive = 0.1
    color: Color = (1.0, 0.0, 0.0, 1.0)
    place: Role("value") | Vec3 | None = None
    shape: Literal["square", "sphere"] = "square"


@register("camera", "camera")
class Camera(Params):
    """A fixed camera rendering `width` x `height` RGB (and segmentation)."""

    width: int = Field(default=80, ge=8, le=4096)
    height: int = Field(default=64, ge=8, le=4096)
    position: Vec3 = (0.0, 0.0, 3.0)
    look_at: Vec3 = (0.0, 0.0, 0.0)
    fovy: float = Field(default=45.0, gt=0, lt=180)


@register("element", "light")
class Light(Params):
    """A directional light."""

    position: Vec3 = (0.0, 0.0, 4.0)
    direction: Vec3 = (0.0, 0.0, -1.0)
    diffuse: float = 0.8
