# mypy: disable-error-code="valid-type"
"""Scene element kinds: robots, objects, cameras, lights.

Physics for each kind comes with the backends (`backends/`); here is what a
spec may say about it. Units: lengths and positions in metres, masses in kg,
angles in degrees unless a field says otherwise, times in seconds, forces in
newtons, torques in newton-metres. Colours are rgba in [0, 1]. Files from a
simulator's data folder (`pybullet_data`) are named relative to that folder.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, BeforeValidator, Field, ValidationInfo, field_validator, model_validator

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Calls, Color, DataFile, Decl, IntRange, Positive, Vec2, Vec3, int_range

Placement = Calls("uniform", "fixed", "drop") | Vec3 | None


def _links(v: list[float]) -> list[float]:
    if not 1 <= len(v) <= 12:
        raise ValueError(f"expected 1 to 12 link lengths, found {len(v)}")
    if any(x <= 0 for x in v):
        raise ValueError(f"expected positive link lengths, found {v}")
    return v


def _positive_vec(v: tuple[float, ...]) -> tuple[float, ...]:
    if any(x <= 0 for x in v):
        raise ValueError(f"expected positive sizes, found {list(v)}")
    return v


PositiveVec3 = Annotated[Vec3, AfterValidator(_positive_vec)]
PositiveVec2 = Annotated[Vec2, AfterValidator(_positive_vec)]


# ---- robots ----------------------------------------------------------------------
@register("robot", "planar_arm")
class PlanarArm(Params):
    """An N-link planar arm on hinge joints about z with a fingertip site at the
    end of the last link (§3.4.3; GPS fork `mjc_models/arm_*_reach_colors*.xml`).

    `links` are link lengths in metres; `torque_limit` bounds each actuator in
    N·m (the thesis' arms use ±2); `joint_range` is in degrees either side of
    zero (180 means unlimited); `damping` in N·m·s/rad.
    """

    links: Annotated[list[float], AfterValidator(_links)]
    torque_limit: Positive = 2.0
    control: Literal["torque", "position"] = "torque"
    damping: float = Field(default=0.0, ge=0)
    link_radius: Positive = 0.04
    joint_range: float = Field(default=180.0, gt=0, le=180)
    base: Vec3 = (0.0, 0.0, 0.0)
    color: Color = (0.7, 0.7, 0.7, 1.0)


@register("robot", "kuka_iiwa")
class KukaIiwa(Params):
    """The 7-DoF KUKA LBR iiwa with a two-finger gripper from pybullet_data
    (§5.5, App. A.2; `pybullet_envs/bullet/kuka_diverse_object_gym_env.py`).

    `model` names the robot file inside pybullet_data. `control`: `joint`
    (joint position targets), `cartesian` (end-effector displacement in metres
    per step, wrist yaw in degrees, gripper open/close — the grasping action of
    §5.5), or `pick_place` (a 4-d action: grasp at (x0, y0), place at (x1, y1),
    heights chosen automatically — §6.4.2). `max_step` bounds a cartesian
    displacement per control step (m), `max_force` the joint motors (N).
    """

    model: DataFile = "kuka_iiwa/kuka_with_gripper2.sdf"
    control: Literal["joint", "cartesian", "pick_place"] = "cartesian"
    base: Vec3 = (-0.1, 0.0, 0.07)
    max_step: Positive = 0.05
    max_force: Positive = 200.0
    gripper: bool = True
    workspace: tuple[Vec2, Vec2] | None = None  # ((x_lo, x_hi), (y_lo, y_hi)) in metres


# ---- static scenery -------------------------------------------------------------
@register("element", "floor")
class Floor(Params):
    """A flat ground plane, `size` = (x, y) extent in metres (every scene of §3.4)."""

    size: PositiveVec2 = (4.0, 4.0)
    color: Color = (0.9, 0.9, 0.9, 1.0)
    friction: Positive = 1.0


@register("element", "table")
class Table(Params):
    """A table: a top of `size` (x, y) metres whose surface is `height`
    metres above the floor, on four legs (App. A.2: the bin's table)."""

    size: PositiveVec2 = (1.0, 1.0)
    height: Positive = 0.6
    place: Placement = None
    color: Color = (0.6, 0.45, 0.3, 1.0)


@register("element", "tray")
class Tray(Params):
    """An open bin (tray) with four walls: inner `size` (x, y, wall height) in
    metres, or the pybullet_data model named by `file` (§5.5: the grasping bin)."""

    size: PositiveVec3 = (0.6, 0.6, 0.1)
    wall: Positive = 0.02
    file: DataFile | None = None
    place: Placement = None
    color: Color = (0.5, 0.5, 0.5, 1.0)


@register("element", "light")
class Light(Params):
    """A directional light at `position` pointing along `direction`;
    `diffuse` is its intensity in [0, 1] (what the cameras of §3.4.3 see by)."""

    position: Vec3 = (0.0, 0.0, 4.0)
    direction: Vec3 = (0.0, 0.0, -1.0)
    diffuse: float = Field(default=0.8, ge=0, le=1)


@register("camera", "camera")
class Camera(Params):
    """A camera rendering `width` x `height` RGB images (and segmentation).

    `fixed` cameras sit at `position` looking at `look_at`; a `wrist` camera
    rides on the robot's end effector (§5.5.3). `fovy` is the vertical field of
    view in degrees; `near`/`far` clip distances in metres.
    """

    width: int = Field(default=80, ge=8, le=4096)
    height: int = Field(default=64, ge=8, le=4096)
    position: Vec3 = (0.0, 0.0, 3.0)
    look_at: Vec3 = (0.0, 0.0, 0.0)
    up: Vec3 = (0.0, 1.0, 0.0)
    fovy: float = Field(default=45.0, gt=0, lt=180)
    near: Positive = 0.01
    far: Positive = 10.0
    mount: Literal["fixed", "wrist"] = "fixed"

    @field_validator("far")
    @classmethod
    def _far_beyond_near(cls, v: float, info: ValidationInfo) -> float:
        near = info.data.get("near", 0.01)
        if v <= near:
            raise ValueError(f"expected `far` beyond `near` ({near}), found {v}")
        return v


# ---- objects on the table ----------------------------------------------------------
@register("element", "block")
class Block(Params):
    """A box-shaped block: `size` is the edge of a cube or (x, y, z) extents in
    metres; fixed in place unless `free = true` (then it can be pushed).
    `mass` in kg, `friction` the sliding coefficient (§3.4.3, §3.4.5). A free
    block rests on the floor and may turn; with `rotate = false` it slides in
    the plane without turning or touching the floor, slowed by `damping`
    (N s/m), as the block of the thesis' push models (two slide joints)."""

    size: Positive | PositiveVec3 = 0.2
    color: Color = (0.5, 0.5, 0.5, 1.0)
    place: Placement = None
    free: bool = False
    mass: Positive = 1.0
    friction: Positive = 1.0
    rotate: bool = True
    damping: float = Field(default=0.5, ge=0)

    @model_validator(mode="after")
    def _rotate_needs_free(self) -> Block:
        if not self.rotate and not self.free:
            raise ValueError("`rotate = false` is for a free block: add `free = true` (a fixed block never turns)")
        return self

    def no_effect(self) -> dict[str, str]:
        if not self.free:
            fixed = "a fixed block neither moves nor touches anything; add `free = true` to push it"
            return {"mass": fixed, "friction": fixed, "damping": fixed}
        if self.rotate:
            return {"damping": "it slows a block that slides without turning (`rotate = false`); "
                               "a block that turns is slowed by its friction on the floor"}
        return {}


@register("element", "cube")
class Cube(Params):
    """A small free cube that a gripper can pick up and stack (§6.4.2):
    `size` is its edge in metres, `mass` in kg."""

    size: Positive = 0.05
    color: Color = (0.5, 0.5, 0.5, 1.0)
    place: Placement = None
    mass: Positive = 0.1
    friction: Positive = 1.0


@register("element", "ball")
class Ball(Params):
    """A free sphere of `radius` metres that rolls (§4.5.5: the orange swept
    into a dustpan)."""

    radius: Positive = 0.04
    color: Color = (1.0, 0.55, 0.0, 1.0)
    place: Placement = None
    mass: Positive = 0.1


@register("element", "target")
class Target(Params):
    """A visual-only marker without collision, e.g. a goal square (§3.4.5)."""

    size: Positive = 0.1
    color: Color = (1.0, 0.0, 0.0, 1.0)
    place: Placement = None
    shape: Literal["square", "sphere"] = "square"


@register("element", "drawer")
class Drawer(Params):
    """A drawer on a slide joint (§3.4.4, Fig 3.6): `slide` is the axis it moves
    along in the arm's plane (`horizontal` = x, `vertical` = y), `travel` its
    slide range in metres, `size` the (x, y, z) extents of its body, `handle`
    the length of the handle the fingertip pushes against (0: no handle).
    `damping` resists sliding, in N·s/m."""

    slide: Literal["horizontal", "vertical"]
    size: PositiveVec3 = (0.3, 0.15, 0.1)
    travel: Positive = 0.4
    handle: float = Field(default=0.06, ge=0)
    place: Placement = None
    color: Color = (0.5, 0.5, 0.5, 1.0)
    damping: float = Field(default=1.0, ge=0)
    friction: Positive = 0.5


@register("element", "peg")
class Peg(Params):
    """A peg mounted at the robot's fingertip (§3.4.5): a cylinder of `length`
    and `radius` metres continuing the last link."""

    length: Positive = 0.1
    radius: Positive = 0.02
    color: Color = (0.3, 0.3, 0.3, 1.0)
    mount: Literal["fingertip"] = "fingertip"


@register("element", "hole")
class Hole(Params):
    """A hole the peg goes into, marked by a square (§3.4.5: a black square):
    `width` is the opening and `depth` how deep it goes, in metres;
    `marker_size` the side of the coloured square drawn around it."""

    width: Positive = 0.06
    depth: Positive = 0.1
    marker_size: Positive = 0.12
    marker_color: Color = (0.0, 0.0, 0.0, 1.0)
    place: Placement = None

    @field_validator("marker_size")
    @classmethod
    def _marker_covers_opening(cls, v: float, info: ValidationInfo) -> float:
        width = info.data.get("width", 0.0)
        if v < width:
            raise ValueError(f"expected a marker at least as wide as the opening ({width}), found {v}")
        return v


@register("element", "box")
class Box(Params):
    """An open-topped box that objects can be placed into (§6.4.2): inner `size`
    (x, y, z) in metres, walls `wall` thick. A `lid` element may close it."""

    size: PositiveVec3 = (0.15, 0.15, 0.08)
    wall: Positive = 0.01
    color: Color = (0.55, 0.35, 0.2, 1.0)
    place: Placement = None
    mass: Positive = 0.5


@register("element", "lid")
class Lid(Params):
    """The lid of a declared `box` (§6.4.2), `thickness` metres thick and
    `overhang` metres wider than the box on each side; `closed` lids start on
    the box. The lid is itself an object that can be grasped and placed."""

    box: Decl("element")
    thickness: Positive = 0.01
    overhang: float = Field(default=0.01, ge=0)
    closed: bool = True
    color: Color = (0.45, 0.3, 0.15, 1.0)
    mass: Positive = 0.1


@register("element", "dustpan")
class Dustpan(Params):
    """A dustpan: a flat plate `width` x `depth` metres with walls of
    `wall_height` on three sides, open towards -y (§4.5.5)."""

    width: Positive = 0.25
    depth: Positive = 0.2
    wall_height: Positive = 0.05
    color: Color = (0.1, 0.3, 0.8, 1.0)
    place: Placement = None


# ---- objects from simulator data files ----------------------------------------------
@register("element", "urdf_object")
class UrdfObject(Params):
    """One object loaded from a URDF file in pybullet_data (e.g.
    `objects/mug.urdf`, §4.5; App. A.2's scanned objects); `scale` multiplies
    its size, `color` overrides its visual colour, `fixed` welds it to the
    world."""

    file: DataFile
    scale: Positive = 1.0
    color: Color | None = None
    place: Placement = None
    fixed: bool = False


@register("element", "mesh_object")
class MeshObject(Params):
    """A rigid object from a mesh file in the data folder (mugs, bowls, bottles;
    §4.5, §5.5): `file` is the visual mesh, `collision` an optional convex
    collision mesh (default: the visual one); `mass` in kg."""

    file: DataFile
    collision: DataFile | None = None
    scale: Positive = 1.0
    mass: Positive = 0.2
    color: Color | None = None
    place: Placement = None


def _ids(v: object) -> tuple[int, int] | list[int]:
    """An inclusive range `0..43`, or an explicit list of distinct ids."""
    if not isinstance(v, list):
        return int_range(v)
    if not v:
        raise ValueError("expected at least one object id, found an empty list")
    if any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in v):
        raise ValueError(f"expected non-negative whole object ids, found {v}")
    if len(set(v)) != len(v):
        raise ValueError(f"expected distinct object ids, found {v}")
    return list(v)


@register("element", "object_set")
class ObjectSet(Params):
    """A pool of objects from numbered data files, of which each episode drops
    `per_scene` (a count range, e.g. `1..6`) into the scene (§5.5, App. A.2:
    up to 6 objects per bin, sampled without replacement).

    `files` is a path template with `{id}` (format spec allowed, e.g.
    `"random_urdfs/{id:03d}/{id:03d}.urdf"`); `ids` an inclusive range `0..43`
    or a list of ids. `place` is where they are dropped (e.g. `drop(into = bin)`).
    """

    files: DataFile
    ids: Annotated[tuple[int, int] | list[int], BeforeValidator(_ids)]
    replacement: bool = False
    per_scene: IntRange = (1, 1)
    scale: Positive = 1.0
    place: Placement = None

    @field_validator("files")
    @classmethod
    def _has_id(cls, v: str) -> str:
        if "{id" not in v:
            raise ValueError(f"expected a template with `{{id}}` such as \"random_urdfs/{{id:03d}}/{{id:03d}}.urdf\", found \"{v}\"")
        return v

    @field_validator("per_scene")
    @classmethod
    def _enough_objects(cls, v: tuple[int, int], info: ValidationInfo) -> tuple[int, int]:
        ids = info.data.get("ids")
        if ids is None or info.data.get("replacement", False):
            return v
        pool = len(ids) if isinstance(ids, list) else ids[1] - ids[0] + 1
        if v[1] > pool:
            raise ValueError(f"expected at most {pool} objects per scene (the pool's size, drawn without "
                             f"replacement), found up to {v[1]}")
        return v

    def count(self) -> int:
        """How many objects the pool holds."""
        if isinstance(self.ids, list):
            return len(self.ids)
        return self.ids[1] - self.ids[0] + 1

    def paths(self) -> list[str]:
        """The data files of every object in the pool, in id order."""
        ids = self.ids if isinstance(self.ids, list) else range(self.ids[0], self.ids[1] + 1)
        return [self.files.format(id=i) for i in ids]
