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

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from compodsl import registry
from compodsl.errors import CompoError, Diagnostic
from compodsl.scene import Scene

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
    and the joint-space inertia: `tau = M J⁺ a + bias`, with
    `J⁺ = Jᵀ (J Jᵀ + λ² I)⁻¹`, plus joint damping in J's null space so a
    redundant arm does not drift. When the torque exceeds the actuator
    limits the whole vector is scaled down, keeping its direction.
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

    def carrot(self, x: Array, goal: Array) -> Array:
        """The point `lookahead` metres along the path to the goal that sweeps
        around the robot's base in polar coordinates: a straight line would
        cross the base, where the arm is singular and folding it costs more
        torque than it has."""
        b = self.base
        r0, r1 = np.hypot(*(x - b)[:2]), np.hypot(*(goal - b)[:2])
        if min(r0, r1) < 1e-6:
            return goal
        a0, a1 = np.arctan2(*(x - b)[1::-1]), np.arctan2(*(goal - b)[1::-1])
        da = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
        dr, dz = r1 - r0, goal[2] - x[2]
        length = float(np.sqrt(dr**2 + (0.5 * (r0 + r1) * da) ** 2 + dz**2))
        if length <= self.lookahead:
            return goal
        f = self.lookahead / length
        r, a = r0 + f * dr, a0 + f * da
        return np.array([b[0] + r * np.cos(a), b[1] + r * np.sin(a), x[2] + f * dz])

    def torque(self, target: Sequence[float] | Array) -> Array:
        sim = self.sim
        x, v = sim.site_position(self.tip), sim.site_velocity(self.tip)
        jac = sim.site_jacobian(self.tip)
        qd = sim.qvel()
        kv = 2.0 * np.sqrt(self.gain)
        goal = np.asarray(target, dtype=float)
        heading = self.carrot(x, goal) - x
        norm = float(np.linalg.norm(heading))
        speed = min(self.max_speed, (self.gain / kv) * float(np.linalg.norm(goal - x)))
        v_goal = heading * (speed / norm) if norm > 1e-9 else np.zeros(3)
        accel = kv * (v_goal - v)
        rows = np.abs(jac).sum(axis=1) > 1e-9  # a planar arm cannot move along z: drop that row
        j = jac[rows]
        pinv = j.T @ np.linalg.inv(j @ j.T + self.damping**2 * np.eye(len(j)))
        qdd = pinv @ accel[rows] - (np.eye(len(qd)) - pinv @ j) @ (kv * qd)
        if isinstance(sim, DynamicsSim):
            tau = sim.mass_matrix() @ qdd + sim.bias_torques()
        else:  # a backend without dynamics queries: unit inertia, no compensation
            tau = qdd
        return _scale_into(tau, self.low, self.high)


def _scale_into(tau: Array, low: Array, high: Array) -> Array:
    """Scale `tau` uniformly so every entry lies in [low, high] (direction kept)."""
    over = np.maximum(tau / np.where(tau > 0, high, np.inf), tau / np.where(tau < 0, low, -np.inf))
    k = float(over.max(initial=0.0))
    return tau / k if k > 1.0 else tau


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
    return OperationalSpace(sim, robot.fingertip, low, high, base, gain, damping)


def _target(scene: Scene) -> str:
    task = scene.task
    if task is None or task.target is None:
        raise CompoError(Diagnostic("E604", f"world `{scene.world}` has no task target for the expert", None))
    return task.target


@expert_impl("reach_osc")
class ReachExpert:
    """Reach the task's target with the fingertip (§3.4.3)."""

    def __init__(self, params: Any, scene: Scene, sim: Any) -> None:
        self.osc = controller(scene, sim, float(params.gain), float(params.damping))
        self.sim = sim
        self.target = _target(scene)

    def reset(self) -> None:
        pass

    def act(self) -> Array:
        return self.osc.torque(self.sim.element_position(self.target))


class WaypointExpert:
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

    def act(self) -> Array:
        points = self.waypoints()
        tip = self.sim.site_position(self.osc.tip)
        while self.stage < len(points) - 1 and np.linalg.norm(points[self.stage] - tip) < self.tolerance:
            self.stage += 1
        return self.osc.torque(points[self.stage])


def _task_element(scene: Scene, *fields: str) -> str:
    task = scene.task
    for f in fields:
        if task is not None and f in task.elements:
            return task.elements[f]
    raise CompoError(Diagnostic("E604", f"the task of world `{scene.world}` names no {' or '.join(fields)}", None))


@expert_impl("push_waypoints")
class PushExpert(WaypointExpert):
    """Push a block to its goal: to a point well behind the block on the
    goal line (approaching from behind so the arm does not sweep the block
    away), then close in to `offset` behind it and push along the line from
    the block's current position to the goal, re-aimed every step."""

    def waypoints(self) -> list[Array]:
        block = self.sim.element_position(_task_element(self.scene, "block", "object"))
        goal = self.sim.element_position(_task_element(self.scene, "goal", "target"))
        d = goal - block
        d[2] = 0.0
        d /= max(float(np.linalg.norm(d)), 1e-6)
        tip_z = self.sim.site_position(self.osc.tip)[2]
        offset = float(self.params.offset)
        far = block - 2.0 * offset * d
        behind = block - offset * d
        push = goal - 0.5 * offset * d
        for point in (far, behind, push):
            point[2] = tip_z
        return [far, behind, push]

    def act(self) -> Array:
        points = self.waypoints()
        tip = self.sim.site_position(self.osc.tip)
        if self.stage < 2 and np.linalg.norm(points[self.stage] - tip) < self.tolerance:
            self.stage += 1
        return self.osc.torque(points[self.stage])


@expert_impl("drawer_waypoints")
class DrawerExpert(WaypointExpert):
    """Slide a drawer: to the handle's far side, then along the slide axis."""

    def waypoints(self) -> list[Array]:
        drawer = self.sim.element_position(_task_element(self.scene, "drawer", "object"))
        goal = self.sim.element_position(_task_element(self.scene, "goal", "target")) \
            if self.scene.task is not None and ("goal" in self.scene.task.elements) else drawer
        d = goal - drawer
        d[2] = 0.0
        n = float(np.linalg.norm(d))
        d = d / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])
        tip_z = self.sim.site_position(self.osc.tip)[2]
        start = drawer - float(self.params.offset) * d
        start[2] = tip_z
        end = start + float(getattr(self.scene.task.params, "distance", n) if self.scene.task else n) * d
        return [start, end]
