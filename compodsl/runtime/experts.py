"""Experts: analytic controllers that demonstrate a world's task (runtime stage 1).

An expert is built per world from the `train` block's expert call (its
validated parameters), the world's lowered `Scene` and its running `Sim`,
and returns one control vector per step. Experts may read privileged
simulator state (the fingertip Jacobian, the joint-space inertia, element
positions); the policies they teach see only their declared observations.

Every expert here is generic over the robots a spec can declare: the
controller only uses the robot's joints, its fingertip site and the
backend's dynamics queries, never a robot's name or link count.

Implementations attach to the vocabulary's `expert` kinds by name with
`@expert_impl("reach_osc")` (stored in `Kind.impls["runtime"]` and in
`EXPERTS`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from compodsl import registry
from compodsl.errors import CompoError, Diagnostic
from compodsl.scene import PlanarChain, Scene, SceneElement, planar_chain

Array = np.ndarray


class Expert(Protocol):
    """One world's demonstrator; `reset` once per episode, then `act` each step."""

    def reset(self) -> None: ...
    def act(self) -> Array: ...


ExpertFactory = Callable[[Any, Scene, Any], Expert]
EXPERTS: dict[str, ExpertFactory] = {}


def expert_impl(name: str) -> Callable[[ExpertFactory], ExpertFactory]:
    """Attach an implementation to the registered expert kind `name`."""

    def wrap(factory: ExpertFactory) -> ExpertFactory:
        kind = registry.get(name)
        if kind is None or kind.role != "expert":
            raise KeyError(f"no expert kind `{name}` is registered")
        kind.impls["runtime"] = factory
        EXPERTS[name] = factory
        return factory

    return wrap


def build_expert(kind: str, params: Any, scene: Scene, sim: Any) -> Expert:
    """The expert of `kind` for one world; a kind without an implementation is a diagnostic."""
    factory = EXPERTS.get(kind)
    if factory is None:
        raise CompoError(Diagnostic("E601", f"expert `{kind}` has no runtime implementation yet", None,
                                    "implemented experts: " + ", ".join(sorted(EXPERTS))))
    return factory(params, scene, sim)


def act_all(experts: Sequence[Any]) -> list[Array]:
    """Every expert's action this step: those that aim an operational-space
    controller (`AimedExpert`) computed together by `osc_torques`, the others
    (`act()`) one by one."""
    acts: list[Array] = [np.empty(0)] * len(experts)
    aimed = [i for i, ex in enumerate(experts) if isinstance(ex, AimedExpert)]
    if aimed:
        targets = [experts[i].aim() for i in aimed]
        nulls = [experts[i].null_accel() for i in aimed]
        for i, tau in zip(aimed, osc_torques([experts[i].osc for i in aimed], targets, nulls), strict=True):
            acts[i] = tau
    for i, ex in enumerate(experts):
        if not isinstance(ex, AimedExpert):
            acts[i] = ex.act()
    return acts


@runtime_checkable
class DynamicsSim(Protocol):
    """The dynamics queries an operational-space controller needs from a backend."""

    def mass_matrix(self) -> Array: ...
    def bias_torques(self) -> Array: ...


@dataclass
class OperationalSpace:
    """Fingertip position control in operational space, output in joint torques.

    The commanded fingertip acceleration is a critically damped PD towards
    the goal with the approach speed capped at `max_speed` (a torque-limited
    arm cannot follow an unbounded PD without overshooting):
    `a = kv (v* - v)`, `v* = clip(kp/kv (x* - x), max_speed)`. It becomes
    joint torques through the damped least-squares inverse of the Jacobian
    and the joint-space inertia: `tau = M J⁺ a + bias + D qd`, with
    `J⁺ = Jᵀ (J Jᵀ + λ² I)⁻¹`, plus joint damping in J's null space so a
    redundant arm does not drift. `bias` (Coriolis, gravity) and `D qd`
    (the joints' own damping, `joint_damping`, as the scene declares it)
    are the model's forces other than inertia, cancelled so that the arm
    moves as the commanded acceleration says. When the torque exceeds the
    actuator limits the whole vector is scaled down, keeping its direction.
    """

    sim: Any
    tip: str
    low: Array
    high: Array
    base: Array
    gain: float = 8.0
    damping: float = 0.05
    max_speed: float = 1.0
    lookahead: float = 0.3
    joint_damping: Array | None = None  # per robot joint, N m s/rad (None, or all zero: undamped)
    dynamics: bool = field(init=False, default=False)  # the backend answers mass_matrix / bias_torques

    def __post_init__(self) -> None:
        self.dynamics = isinstance(self.sim, DynamicsSim)  # once: a runtime protocol check costs ~15 us
        if self.joint_damping is not None and not np.any(self.joint_damping):
            self.joint_damping = None  # nothing to compensate: the hot path skips the product

    @property
    def damped(self) -> bool:
        return self.joint_damping is not None

    def torque(self, target: Sequence[float] | Array, null: Array | None = None) -> Array:
        """Joint torques towards `target` (one controller: a batch of one, `osc_torques`)."""
        return osc_torques([self], [np.asarray(target, dtype=float)], [null])[0]

    def state(self) -> tuple[Array, Array, Array, Array, Array | None, Array | None]:
        """What the controller reads from the backend: fingertip position, velocity and
        Jacobian, joint velocities, and the inertia and the torques to compensate (None
        without dynamics): the bias (Coriolis, gravity) and the joints' damping."""
        sim = self.sim
        x, v = sim.site_position(self.tip), sim.site_velocity(self.tip)
        jac, qd = sim.site_jacobian(self.tip), sim.qvel()
        if self.dynamics:
            bias = sim.bias_torques()
            damping = self.joint_damping
            return x, v, jac, qd, sim.mass_matrix(), bias if damping is None else bias + damping * qd
        return x, v, jac, qd, None, None


def osc_torques(oscs: Sequence[OperationalSpace], targets: Sequence[Array],
                nulls: Sequence[Array | None] | None = None) -> list[Array]:
    """The torques of several operational-space controllers towards their targets.

    `nulls` gives, per controller, joint accelerations it also wants where they
    do not move the fingertip (projected into the Jacobian's null space; an
    expert keeping its links clear of an object, say), or None.

    Controllers of robots with the same joint count are computed together as
    one set of batched array operations (the lockstep envs of a collection or
    evaluation job are one world's, so usually all of them): the per-env cost
    is then the backend's state queries, not a dozen small numpy calls each.
    A Jacobian row that is zero (a planar arm's z) is zeroed rather than
    dropped: the damped inverse gives it no weight either way."""
    out: list[Array] = [np.empty(0)] * len(oscs)
    groups: dict[tuple[int, bool], list[int]] = {}
    states = [c.state() for c in oscs]
    for i, st in enumerate(states):
        groups.setdefault((st[2].shape[1], st[4] is not None), []).append(i)
    for (_, dynamics), idx in groups.items():
        cs = [oscs[i] for i in idx]
        x, v, jac, qd = (np.stack([states[i][k] for i in idx]) for k in range(4))  # type: ignore[misc]
        goal = np.stack([np.asarray(targets[i], dtype=float) for i in idx])
        gain = np.array([c.gain for c in cs])
        kv = 2.0 * np.sqrt(gain)
        heading = _carrots(x, goal, np.stack([c.base for c in cs]), np.array([c.lookahead for c in cs])) - x
        norm = np.sqrt(np.einsum("ij,ij->i", heading, heading))
        dist = np.sqrt(np.einsum("ij,ij->i", goal - x, goal - x))
        speed = np.minimum(np.array([c.max_speed for c in cs]), (gain / kv) * dist)
        scale = np.divide(speed, norm, out=np.zeros_like(norm), where=norm > 1e-9)
        accel = kv[:, None] * (heading * scale[:, None] - v)
        j = jac * (np.abs(jac).sum(axis=2, keepdims=True) > 1e-9)  # a planar arm cannot move along z
        damp = np.array([c.damping for c in cs]) ** 2
        jjt = j @ j.transpose(0, 2, 1)
        diag = np.arange(jjt.shape[1])
        jjt[:, diag, diag] += damp[:, None]
        pinv = j.transpose(0, 2, 1) @ np.linalg.inv(jjt)
        n = qd.shape[1]
        null = np.eye(n) - pinv @ j
        wanted = -kv[:, None] * qd
        if nulls is not None:
            extra = [nulls[i] for i in idx]
            if any(e is not None for e in extra):
                wanted = wanted + np.stack([np.zeros(n) if e is None else e for e in extra])
        qdd = (pinv @ accel[:, :, None])[..., 0] + (null @ wanted[:, :, None])[..., 0]
        if dynamics:
            mass = np.stack([states[i][4] for i in idx])  # type: ignore[misc]
            bias = np.stack([states[i][5] for i in idx])  # type: ignore[misc]
            tau = (mass @ qdd[:, :, None])[..., 0] + bias
        else:  # a backend without dynamics queries: unit inertia, no compensation
            tau = qdd
        tau = _scale_into(tau, np.stack([c.low for c in cs]), np.stack([c.high for c in cs]))
        for k, i in enumerate(idx):
            out[i] = tau[k]
    return out


def _carrots(x: Array, goal: Array, base: Array, lookahead: Array) -> Array:
    """Per row, the point `lookahead` metres along the path to the goal that
    sweeps around the robot's base in polar coordinates: a straight line would
    cross the base, where the arm is singular and folding it costs more torque
    than it has. Rows already within `lookahead` of the goal (along that path),
    or at the base, get the goal itself."""
    p0, p1 = x - base, goal - base
    r0, r1 = np.hypot(p0[:, 0], p0[:, 1]), np.hypot(p1[:, 0], p1[:, 1])
    a0, a1 = np.arctan2(p0[:, 1], p0[:, 0]), np.arctan2(p1[:, 1], p1[:, 0])
    da = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
    dr, dz = r1 - r0, goal[:, 2] - x[:, 2]
    length = np.sqrt(dr**2 + (0.5 * (r0 + r1) * da) ** 2 + dz**2)
    f = np.divide(lookahead, length, out=np.ones_like(length), where=length > 0)
    r, a = r0 + f * dr, a0 + f * da
    out = np.stack([base[:, 0] + r * np.cos(a), base[:, 1] + r * np.sin(a), x[:, 2] + f * dz], axis=1)
    keep = (np.minimum(r0, r1) < 1e-6) | (length <= lookahead)
    out[keep] = goal[keep]
    return out


def _scale_into(tau: Array, low: Array, high: Array) -> Array:
    """Scale `tau` (or each row of it) uniformly so every entry lies in [low, high] (direction kept)."""
    over = np.maximum(tau / np.where(tau > 0, high, np.inf), tau / np.where(tau < 0, low, -np.inf))
    k = np.maximum(over.max(axis=-1, initial=0.0, keepdims=True), 1.0)
    return tau / k


def controller(scene: Scene, sim: Any, gain: float, damping: float) -> OperationalSpace:
    robot = scene.robot
    if robot is None or robot.fingertip is None:
        raise CompoError(Diagnostic("E602", f"world `{scene.world}` has no robot with a fingertip for the expert",
                                    None, "experts drive a robot's fingertip; add a robot to the world"))
    acts = scene.actuators
    if any(a.mode != "torque" for a in acts):
        raise CompoError(Diagnostic("E603", f"the operational-space expert needs torque control; world "
                                    f"`{scene.world}` has position servos", robot.span,
                                    "declare the robot with `control = \"torque\"`"))
    low = np.array([a.ctrl_range[0] for a in acts])
    high = np.array([a.ctrl_range[1] for a in acts])
    base = np.array(robot.body.pos if robot.body is not None else (0.0, 0.0, 0.0), dtype=float)
    joint_damping = np.array([j.damping for j in robot.joints], dtype=float)
    return OperationalSpace(sim, robot.fingertip, low, high, base, gain, damping, joint_damping=joint_damping)


def _target(scene: Scene) -> str:
    task = scene.task
    if task is None or task.target is None:
        raise CompoError(Diagnostic("E604", f"world `{scene.world}` has no task target for the expert", None))
    return task.target


class AimedExpert:
    """An expert that drives its operational-space controller `osc` towards a
    target it chooses each step (`aim`); `act_all` batches these."""

    osc: OperationalSpace

    def aim(self) -> Array:
        raise NotImplementedError

    def null_accel(self) -> Array | None:
        """Joint accelerations wanted in the fingertip task's null space this step (after `aim`), or None."""
        return None

    def act(self) -> Array:
        target = self.aim()
        return self.osc.torque(target, self.null_accel())


@expert_impl("reach_osc")
class ReachExpert(AimedExpert):
    """Reach the task's target with the fingertip (§3.4.3)."""

    def __init__(self, params: Any, scene: Scene, sim: Any) -> None:
        self.osc = controller(scene, sim, float(params.gain), float(params.damping))
        self.sim = sim
        self.target = _target(scene)

    def reset(self) -> None:
        pass

    def aim(self) -> Array:
        return self.sim.element_position(self.target)


class WaypointExpert(AimedExpert):
    """Follow waypoints (computed from privileged element positions at each
    step) on the operational-space controller; a waypoint is done when the
    fingertip is within `tolerance` of it."""

    tolerance = 0.05

    def __init__(self, params: Any, scene: Scene, sim: Any) -> None:
        self.osc = controller(scene, sim, float(params.gain), 0.05)
        self.osc.max_speed = float(params.speed)
        self.sim, self.scene, self.params = sim, scene, params
        self.stage = 0

    def waypoints(self) -> list[Array]:
        raise NotImplementedError

    def reset(self) -> None:
        self.stage = 0

    def aim(self) -> Array:
        """This step's target for the controller (advancing the stage; may set its speed)."""
        points = self.waypoints()
        tip = self.sim.site_position(self.osc.tip)
        while self.stage < len(points) - 1 and np.linalg.norm(points[self.stage] - tip) < self.tolerance:
            self.stage += 1
        return points[self.stage]


def _task_element(scene: Scene, *fields: str) -> str:
    task = scene.task
    for f in fields:
        if task is not None and f in task.elements:
            return task.elements[f]
    raise CompoError(Diagnostic("E604", f"the task of world `{scene.world}` names no {' or '.join(fields)}", None))


@expert_impl("push_waypoints")
class PushExpert(AimedExpert):
    """Push a block to its goal with the pushing force through the block's centre.

    A box pushed by a round fingertip at a corner, or off the line through
    its centre, turns and slides off the tip within a few steps (docs/results/
    chapter3.md, session 9). So the tip pushes at the point where the ray from
    the block's centre away from the goal leaves the box (its face, tip radius
    out), recomputed every step from the block's position and yaw; with the
    floor's friction of 1 the box then moves along the push, not along the
    face's normal. The tip lines up `offset` metres behind that point, going
    round the block through the side facing the robot's base (a path across
    the far side drags the links over the block), then pushes towards a point
    `LEAD` metres past it at up to `push_speed`, slowing as the block nears
    the goal. It pushes while the tip is near the push line (`SLIP` across,
    from `HOLD_BACK` behind the line-up point to `HOLD_AHEAD` past the
    contact point) and lines up otherwise: a function of the positions
    alone, with no phase flag, so a policy that sees the positions can
    regress its actions (docs/results/chapter3.md, Table 3.2, session 11).

    While it moves, the arm's links are pushed away from the block in the
    fingertip task's null space (a folded arm's elbows otherwise sweep it).
    Needs the backend's element orientation; the link clearance needs a planar
    chain (`compodsl.scene.PlanarChain`) and is skipped for other robots."""

    LEAD = 0.2  # push towards this far past the contact point (m)
    TAPER = 4.0  # push speed per metre left to the goal (1/s)
    MIN_PUSH_SPEED = 0.1
    DONE = 0.02  # block this close to the goal: hold still
    SLIP = 0.05  # the tip pushes while this near the push line (across) ...
    HOLD_BACK, HOLD_AHEAD = 0.04, 0.03  # ... and this near its ends (behind the line-up point, past the contact)
    PASS_MARGIN = 0.01  # the tip passes the block's corner this far out
    RING_MARGIN = 0.04  # the octagon it goes round on lies this far beyond that
    NEAR = 0.05  # within this of the ring, the tip is near the block
    CLEARANCE = 0.25  # links nearer the block's centre than this are pushed away (m)
    REPULSION = 2.0

    def __init__(self, params: Any, scene: Scene, sim: Any) -> None:
        self.osc = controller(scene, sim, float(params.gain), 0.05)
        self.sim, self.scene = sim, scene
        self.block = _task_element(scene, "block", "object")
        self.goal = _task_element(scene, "goal", "target")
        self.offset = float(params.offset)
        self.approach_speed, self.push_speed = float(params.speed), float(params.push_speed)
        self.half = _planar_half_width(scene.element(self.block))
        self.radius = _tip_radius(scene)
        self.chain = planar_chain(scene.robot)
        self._block = np.zeros(2)

    def reset(self) -> None:
        pass

    def contact(self, block: Array, yaw: float, d: Array) -> tuple[Array, Array]:
        """Where the tip's centre pushes the block (planar, at `block`, turned by `yaw`) along
        the unit vector d with the force through its centre, and that face's outward normal."""
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s], [s, c]])
        db = rot.T @ d  # d in the block's frame
        ray = -db * self.half / max(abs(db[0]), abs(db[1]), 1e-9)
        normal = (np.array([-math.copysign(1.0, db[0]), 0.0]) if abs(db[0]) >= abs(db[1])
                  else np.array([0.0, -math.copysign(1.0, db[1])]))
        return block + rot @ (ray + self.radius * normal), rot @ normal

    def aim(self) -> Array:
        sim = self.sim
        block, goal = sim.element_position(self.block)[:2], sim.element_position(self.goal)[:2]
        self._block = block  # for `null_accel`, which runs after `aim`
        tip3 = sim.site_position(self.osc.tip)
        tip = tip3[:2]
        gap = goal - block
        dist = float(np.hypot(*gap))
        if dist < self.DONE:
            self.osc.max_speed = self.push_speed
            return tip3
        d = gap / dist
        point, _ = self.contact(block, _yaw(sim.element_orientation(self.block)), d)
        rel = tip - point
        along, across = float(rel @ d), abs(float(rel[0] * d[1] - rel[1] * d[0]))
        if across < self.SLIP and -self.offset - self.HOLD_BACK < along < self.HOLD_AHEAD:
            self.osc.max_speed = min(max(self.TAPER * dist, self.MIN_PUSH_SPEED), self.push_speed)
            target = point + self.LEAD * d
        else:
            self.osc.max_speed = self.approach_speed
            target = self._route(block, tip, point - self.offset * d)
        return np.array([target[0], target[1], tip3[2]])

    def _route(self, block: Array, tip: Array, line_up: Array) -> Array:
        """The next point towards the line-up point that keeps the tip clear of the block and
        the links off it: far from the block, straight there unless the tip's sweep round the
        base would cross the block's bearing outside it (then first to the block's base side);
        near it, round an octagon about the block through the base side."""
        base = self.osc.base[:2]
        keep = self.half * math.sqrt(2) + self.radius + self.PASS_MARGIN  # the tip's closest pass of the centre
        ring = keep + self.RING_MARGIN
        out = block - base
        ub = out / max(float(np.hypot(*out)), 1e-6)
        if float(np.hypot(*(tip - block))) > ring + self.NEAR:
            if _clear(tip, line_up, block, keep) and not _sweeps(base, tip, line_up, block, ring):
                return line_up
            near = block - ring * ub
            return near if _clear(tip, near, block, keep) else _round(block, tip, near, ring, ub)
        return line_up if _clear(tip, line_up, block, keep) else _round(block, tip, line_up, ring, ub)

    def null_accel(self) -> Array | None:
        """Joint accelerations pushing the arm's links (not the tip's own end) away from the block."""
        if self.chain is None:
            return None
        return link_clearance(self.chain, self.sim.qpos().tolist(), complex(*self._block), self.CLEARANCE,
                              self.REPULSION)


def link_clearance(chain: PlanarChain, q: list[float], block: complex, clearance: float,
                   gain: float) -> Array:
    """Generalised forces of a repulsive potential, `gain (1/d - 1/clearance)`-shaped, between
    points along a planar chain's links and a point in the plane (`block`), for points nearer
    than `clearance`; the last 0.15 m before the fingertip is left out (it must touch)."""
    joints = chain.joints(q)
    tip = joints[-1]
    gen = np.zeros(len(q))
    for j in range(len(q)):
        for f in (0.25, 0.5, 0.75, 1.0):
            point = joints[j] + f * (joints[j + 1] - joints[j])
            r = point - block
            dist = abs(r)
            if abs(point - tip) < 0.15 or not 1e-6 < dist < clearance:
                continue
            force = gain * (1 / dist - 1 / clearance) / dist**2 * (r / dist)
            for i in range(j + 1):  # joint i's torque from a planar force at the point: (z x lever) . force
                lever = point - joints[i]
                gen[i] += -lever.imag * force.real + lever.real * force.imag
    return gen


def _yaw(quat: Array) -> float:
    """Rotation about z of a (w, x, y, z) quaternion."""
    w, x, y, z = (float(v) for v in quat)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _planar_half_width(element: SceneElement) -> float:
    """Half the width of an element's first geom in the plane (a box's larger half extent, a sphere's radius)."""
    if element.body is None or not element.body.geoms:
        raise CompoError(Diagnostic("E604", f"`{element.name}` has no shape for the push expert", element.span))
    g = element.body.geoms[0]
    return float(max(g.size[:2])) if g.shape == "box" else float(g.size[0])


def _tip_radius(scene: Scene) -> float:
    """The radius of the geom the fingertip site sits on (a link's capsule)."""
    robot = scene.robot
    assert robot is not None and robot.body is not None
    for body in robot.body.walk():
        if any(s.name == robot.fingertip for s in body.sites) and body.geoms:
            return float(body.geoms[0].size[0])
    return 0.0


def _clear(a: Array, b: Array, centre: Array, keep: float) -> bool:
    """Whether the segment a-b stays at least `keep` from `centre`."""
    ab = b - a
    length2 = float(ab @ ab)
    f = 0.0 if length2 < 1e-12 else min(1.0, max(0.0, float((centre - a) @ ab) / length2))
    return float(np.hypot(*(centre - (a + f * ab)))) >= keep


def _sweeps(base: Array, tip: Array, to: Array, block: Array, ring: float) -> bool:
    """Whether the tip, moving from `tip` to `to` round the base (as the controller's carrots go),
    crosses the block's bearing farther out than `ring` inside the block."""
    bearing = [math.atan2(p[1] - base[1], p[0] - base[0]) for p in (tip, to, block)]
    span = (bearing[1] - bearing[0] + math.pi) % (2 * math.pi) - math.pi
    off = (bearing[2] - bearing[0] + math.pi) % (2 * math.pi) - math.pi
    if abs(span) < 1e-9 or not min(0.0, span) <= off <= max(0.0, span):
        return False
    r0, r1 = float(np.hypot(*(tip - base))), float(np.hypot(*(to - base)))
    return r0 + off / span * (r1 - r0) > float(np.hypot(*(block - base))) - ring


def _round(block: Array, tip: Array, to: Array, ring: float, outward: Array) -> Array:
    """The next vertex, 45 degrees on, of an octagon of radius `ring` about the block, turning from
    the tip towards `to` the way that does not pass the block's far side (along `outward`)."""
    at = math.atan2(tip[1] - block[1], tip[0] - block[0])
    goal = math.atan2(to[1] - block[1], to[0] - block[0])
    far = math.atan2(outward[1], outward[0])
    turn = (goal - at) % (2 * math.pi)  # counter-clockwise
    if 0 < (far - at) % (2 * math.pi) < turn:
        turn -= 2 * math.pi  # clockwise instead
    step = math.copysign(math.pi / 4, turn)
    angle = at + step if abs(turn) > abs(step) else goal
    return block + ring * np.array([math.cos(angle), math.sin(angle)])


@expert_impl("drawer_waypoints")
class DrawerExpert(WaypointExpert):
    """Slide a drawer by the task's distance in the task's direction: come to
    a point behind the face that motion pushes against (`pull` towards the
    robot's base pushes the far face, `push` away from it the handle's
    grip), `offset` metres clear of it plus the link's radius, then move
    along the slide axis by the distance. The drawer's start position is
    read on the first step of an episode; the waypoints stay fixed after
    that (the drawer moves, the goal does not)."""

    #: Distance from the face of the pre-contact point that the approach aims for first.
    lead = 0.08
    #: Fraction of the arm's reach that a waypoint is pulled in to (a point at full
    #: stretch is singular: the controller crawls towards it and never arrives).
    stretch = 0.92
    #: How far past the goal the pushing tip aims while travel is left.
    push_lead = 0.08

    def __init__(self, params: Any, scene: Scene, sim: Any) -> None:
        super().__init__(params, scene, sim)
        task = scene.task
        assert task is not None
        self.task = task
        self.drawer = _task_element(scene, "drawer", "object")
        self.approach_speed, self.push_speed = float(params.speed), float(params.push_speed)
        robot = scene.robot
        assert robot is not None
        self.reach = float(sum(getattr(robot.params, "links", ()))) or np.inf
        self.radius = float(getattr(robot.params, "link_radius", 0.0))
        self.points: list[Array] | None = None
        self.start, self.direction = np.zeros(3), np.zeros(3)
        self.distance = self.touch = 0.0

    def reset(self) -> None:
        super().reset()
        self.points = None

    def waypoints(self) -> list[Array]:
        if self.points is None:
            self.points = self._plan(self.sim.element_position(self.drawer).copy())
        return self.points

    def _plan(self, start: Array) -> list[Array]:
        p: Any = self.scene.element(self.drawer).params
        axis = 0 if p.slide == "horizontal" else 1
        # the same direction as `task_distance()` for a slide (compodsl.envs)
        away = 1.0 if start[axis] >= 0 else -1.0
        params = self.task.params
        distance = float(getattr(params, "distance", 0.3))
        sign = (-1.0 if getattr(params, "direction", "push") == "pull" else 1.0) * away
        d = np.zeros(3)
        d[axis] = sign
        half = float(p.size[axis]) / 2
        # the handle and its grip sit on the -axis face (towards the base)
        extent = half + (float(p.handle) + 0.02 if sign > 0 and p.handle > 0 else 0.0)
        self.start, self.direction, self.distance = start, d, distance
        self.touch = extent + self.radius  # drawer position to the tip touching its face
        contact = start - d * (self.touch + float(self.params.offset))
        pre = contact - d * self.lead
        tip_z = self.sim.site_position(self.osc.tip)[2]
        points = [self._reachable(pre), self._reachable(contact)]
        for point in points:
            point[2] = tip_z
        return points

    def _push_target(self) -> Array:
        """Closed loop on the drawer's displacement: the tip touching the face,
        moved on by twice the travel still left; it comes to rest touching the face
        when the drawer is at its goal (an open-loop end point overshoots:
        the drawer coasts on after the tip slows)."""
        now = self.sim.element_position(self.drawer)
        d = self.direction
        left = self.distance - float((now - self.start) @ d)
        # aiming past the goal by the travel left (at most `push_lead`) keeps the tip's
        # speed from decaying against the drawer's damping long before the goal, yet
        # slow enough at the end that the drawer does not coast past it
        left = max(left, 0.0)
        target = now - d * self.touch + d * (left + min(left, self.push_lead))
        target[2] = self.sim.site_position(self.osc.tip)[2]
        return self._reachable(target)

    def _reachable(self, point: Array) -> Array:
        """`point`, pulled towards the base along its ray to within `stretch` of the arm's reach."""
        rel = point - self.osc.base
        r = float(np.hypot(rel[0], rel[1]))
        limit = self.stretch * self.reach
        if r <= limit:
            return point.copy()
        out = self.osc.base + rel * (limit / r)
        out[2] = point[2]
        return out

    def aim(self) -> Array:
        points = self.waypoints()
        tip = self.sim.site_position(self.osc.tip)
        while self.stage < len(points) and np.linalg.norm(points[self.stage] - tip) < self.tolerance:
            self.stage += 1
        if self.stage < len(points):
            self.osc.max_speed = self.approach_speed
            return points[self.stage]
        self.osc.max_speed = self.push_speed
        return self._push_target()


@expert_impl("peg_insertion")
class PegExpert:
    """Insert the peg at the arm's tip into the slot (§3.4.5): the slot runs
    along +y from its opening, so the expert controls the peg tip's position
    *and* the last link's heading (a planar arm's heading is the sum of its
    joint angles), first to `hover` metres in front of the opening with the
    peg pointing along +y, then along the slot's axis at up to `speed` m/s to
    the task's depth. Operational space on three rows, position and heading:
    the same damped least-squares, inertia and bias terms as `reach_osc`."""

    heading = np.pi / 2  # +y: into the slot
    tolerance = 0.02

    def __init__(self, params: Any, scene: Scene, sim: Any) -> None:
        self.osc = controller(scene, sim, float(params.gain), 0.05)
        self.sim, self.scene, self.params = sim, scene, params
        task = scene.task
        assert task is not None
        peg = scene.element(_task_element(scene, "peg"))
        self.tip = f"{peg.path}/tip" if peg.kind == "peg" else self.osc.tip
        self.hole = _task_element(scene, "hole")
        self.depth = float(getattr(task.params, "depth", 0.05))
        self.stage = 0

    def reset(self) -> None:
        self.stage = 0

    def act(self) -> Array:
        h = self.sim.element_position(self.hole)
        hover = np.array([h[0], h[1] - float(self.params.hover), 0.0])
        inside = np.array([h[0], h[1] + self.depth, 0.0])
        tip = self.sim.site_position(self.tip)
        hover[2] = inside[2] = tip[2]
        aligned = abs(self._heading_error()) < 0.1
        if self.stage == 0 and np.linalg.norm(hover - tip) < self.tolerance and aligned:
            self.stage = 1
        if self.stage == 0:
            return self._torque(hover, max_speed=1.0)
        return self._torque(inside, max_speed=float(self.params.speed))

    def _heading_error(self) -> float:
        err = self.heading - float(np.sum(self.sim.qpos()))
        return float((err + np.pi) % (2 * np.pi) - np.pi)

    def _torque(self, goal: Array, max_speed: float) -> Array:
        osc, sim = self.osc, self.sim
        x, qd = sim.site_position(self.tip), sim.qvel()
        jac = sim.site_jacobian(self.tip)
        v = jac @ qd  # backends report site velocities for fingertips only
        kp = osc.gain
        kv = 2.0 * np.sqrt(kp)
        speed = min(max_speed, (kp / kv) * float(np.linalg.norm(goal - x)))
        d = goal - x
        n = float(np.linalg.norm(d))
        v_goal = d * (speed / n) if n > 1e-9 else np.zeros(3)
        rows = np.abs(jac).sum(axis=1) > 1e-9
        j = np.vstack([jac[rows], np.ones((1, len(qd)))])  # heading = sum of joint angles
        accel = np.concatenate([kv * (v_goal - v)[rows],
                                [kp * self._heading_error() - kv * float(np.sum(qd))]])
        pinv = j.T @ np.linalg.inv(j @ j.T + osc.damping**2 * np.eye(len(j)))
        qdd = pinv @ accel - (np.eye(len(qd)) - pinv @ j) @ (kv * qd)
        tau = sim.mass_matrix() @ qdd + sim.bias_torques() if osc.dynamics else qdd
        return _scale_into(tau, osc.low, osc.high)
