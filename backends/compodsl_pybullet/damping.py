"""MuJoCo's implicit joint damping, applied to Bullet's explicit step.

MuJoCo's Euler step integrates joint damping implicitly: the damping torque is
-D v' at the step's end velocity v' = v + h a, where (M + h D) a = tau - bias - D v.
Bullet's own joint damping is -D v from the start velocity, which is unstable at
MuJoCo's timestep for a damped 4-link arm's fastest mode (docs/backends.md,
*damping*). So the backend turns Bullet's joint damping off and, before every
physics step, sets each damped body's torque to tau - D v' from Bullet's mass
matrix and inverse dynamics; Bullet's explicit step then reproduces MuJoCo's to
rounding. Contact forces, which MuJoCo's solve includes, are not known before
the step and are left out of a.

Two forms of one formula: `PybulletSim._implicit_damping` solves one body's
system on Python floats (for a handful of joints numpy's call overhead alone
costs what the whole elimination does), and `DampingBatch` solves the systems
of many worlds' bodies with one numpy call per joint count, for `PybulletBatch`.
`test_the_batched_damping_equals_the_single_bodys` holds them together.
"""

from __future__ import annotations

from collections.abc import Sequence
from operator import itemgetter
from typing import NamedTuple

import numpy as np

from compodsl_pybullet.quiet import import_pybullet

p = import_pybullet()

_ANGLE, _VELOCITY = itemgetter(0), itemgetter(1)  # of a getJointStates entry


def _solve(b: list[float], a: list[list[float]]) -> list[float]:
    """x with a x = b, by Gaussian elimination without pivoting (a is symmetric positive
    definite: a mass matrix plus a non-negative diagonal), on Python floats."""
    n = len(b)
    a, b = [list(row) for row in a], list(b)
    for k in range(n):
        ak, bk = a[k], b[k]
        for i in range(k + 1, n):
            ai = a[i]
            f = ai[k] / ak[k]
            for j in range(k + 1, n):
                ai[j] -= f * ak[j]
            b[i] -= f * bk
    x = [0.0] * n
    for i in range(n - 1, -1, -1):
        ai, s = a[i], b[i]
        for j in range(i + 1, n):
            s -= ai[j] * x[j]
        x[i] = s / ai[i]
    return x


class DampedBody(NamedTuple):
    """A body with damped joints, whose damping `PybulletSim._implicit_damping` applies."""

    uid: int
    joints: list[int]  # its movable joints, the order of PyBullet's dynamics calls
    damping: list[float]  # per joint, from its URDF
    actuated: list[int] | None  # the robot's actuators' places among `joints` (None: not the robot)
    unused: list[float]  # zeros, one per joint: the targets and gains TORQUE_CONTROL ignores, inverse dynamics' qdd


class _SameWidth(NamedTuple):
    """The damped bodies of one joint count and actuator count, solved with one numpy call."""

    bodies: list[tuple[int, DampedBody]]  # (client, body)
    damping: np.ndarray  # (k, n)
    h_damping: np.ndarray  # (k, n, n): h D on the diagonal
    applied: np.ndarray  # (k, n): the actuators' torques on each body's joints this control step
    robot_rows: np.ndarray  # rows of `applied` that are a robot's
    robot_cols: np.ndarray  # (rows, actuators): where each robot's actuators act among its joints
    robot_worlds: np.ndarray  # the control row each robot row takes


class DampingBatch:
    """The damped bodies of many PyBullet clients (one per world), given their
    implicit damping torques for one physics step at a time: per body the three
    reads of its state, mass matrix and bias (one binding call each, positional),
    then one numpy solve per joint count for all of them, then one torque call
    per body with its actuators' torques and its damping added. `control(ctrl)`
    sets the actuators' torques (held over the control step's physics steps);
    `apply()` sets the torques of the next physics step, before the caller steps
    every client."""

    def __init__(self, members: Sequence[tuple[int, Sequence[DampedBody]]], timestep: float) -> None:
        """`members`: per row of the control array `control` takes, that world's client and damped
        bodies (none: a world stepped otherwise)."""
        self.h = timestep
        # grouped by joint count (one solve each) and actuator count (one indexed assignment each)
        by_width: dict[tuple[int, int], list[tuple[int, DampedBody, int]]] = {}
        for m, (client, bodies) in enumerate(members):
            for b in bodies:
                by_width.setdefault((len(b.joints), len(b.actuated or ())), []).append((client, b, m))
        self.groups: list[_SameWidth] = []
        for (n, nu), entries in by_width.items():
            d = np.array([b.damping for _, b, _ in entries], dtype=float).reshape(len(entries), n)
            hd = np.zeros((len(entries), n, n))
            diag = np.arange(n)
            hd[:, diag, diag] = timestep * d
            robots = [(r, b.actuated, m) for r, (_, b, m) in enumerate(entries) if b.actuated]
            self.groups.append(_SameWidth(
                [(c, b) for c, b, _ in entries], d, hd, np.zeros((len(entries), n)),
                np.array([r for r, _, _ in robots], dtype=np.intp).reshape(-1, 1),
                np.array([cols for _, cols, _ in robots], dtype=np.intp).reshape(len(robots), nu),
                np.array([m for _, _, m in robots], dtype=np.intp)))

    def control(self, ctrl: np.ndarray) -> None:
        """The actuators' torques for this control step: row m of `ctrl` is member m's (its first entries)."""
        for g in self.groups:
            if len(g.robot_rows):
                g.applied[g.robot_rows, g.robot_cols] = ctrl[g.robot_worlds, :g.robot_cols.shape[1]]

    def torques(self) -> list[tuple[int, DampedBody, list[float]]]:
        """Per body (client, body, torque): its actuators' torque plus its implicit damping's,
        for the physics step from the clients' present state."""
        states, mass_matrix, inverse_dynamics = p.getJointStates, p.calculateMassMatrix, p.calculateInverseDynamics
        out: list[tuple[int, DampedBody, list[float]]] = []
        for g in self.groups:
            per_joint: list[tuple[float, ...]] = []
            masses, biases = [], []
            for c, b in g.bodies:
                st = states(b.uid, b.joints, c)
                per_joint.extend(st)
                q, v = list(map(_ANGLE, st)), list(map(_VELOCITY, st))
                masses.append(mass_matrix(b.uid, q, 0, c))  # positional: (body, q, flags, client)
                biases.append(inverse_dynamics(b.uid, q, v, b.unused, 0, c))
            k, n = g.applied.shape
            v_all = np.fromiter(map(_VELOCITY, per_joint), float, k * n).reshape(k, n)
            rhs = g.applied - np.array(biases) - g.damping * v_all
            acc = np.linalg.solve(np.array(masses) + g.h_damping, rhs[..., None])[..., 0]
            total = g.applied - g.damping * (v_all + self.h * acc)
            out.extend((c, b, t) for (c, b), t in zip(g.bodies, total.tolist()))
        return out

    def apply(self) -> None:
        """Set every body's torque for the next physics step (`torques`)."""
        setm, torque = p.setJointMotorControlArray, p.TORQUE_CONTROL
        for c, b, t in self.torques():
            setm(b.uid, b.joints, torque, b.unused, b.unused, t, b.unused, b.unused, c)
