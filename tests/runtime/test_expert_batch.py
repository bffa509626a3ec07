"""Batched operational-space control (`osc_torques`, `act_all`) equals the
controller written out for one robot at a time, as the docstring of
`OperationalSpace` states it (the Jacobian's zero row dropped, an explicit
damped pseudo-inverse, the joints' damping compensated), on 3- and 4-joint
arms in one batch."""

from __future__ import annotations

import numpy as np
import pytest

import compodsl
from compodsl import registry
from compodsl.runtime.experts import act_all, build_expert, osc_torques

SPEC = "specs/modular/reach_positions.compo"


def one_robot(osc, target):  # type: ignore[no-untyped-def]
    """The controller for one robot, step by step (the form the batch must equal)."""
    sim = osc.sim
    x, v = sim.site_position(osc.tip), sim.site_velocity(osc.tip)
    jac, qd = sim.site_jacobian(osc.tip), sim.qvel()
    kv = 2.0 * np.sqrt(osc.gain)
    goal = np.asarray(target, dtype=float)
    b = osc.base
    r0, r1 = np.hypot(*(x - b)[:2]), np.hypot(*(goal - b)[:2])
    a0, a1 = np.arctan2(*(x - b)[1::-1]), np.arctan2(*(goal - b)[1::-1])
    da = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
    dr, dz = r1 - r0, goal[2] - x[2]
    length = float(np.sqrt(dr**2 + (0.5 * (r0 + r1) * da) ** 2 + dz**2))
    if min(r0, r1) < 1e-6 or length <= osc.lookahead:
        carrot = goal
    else:
        f = osc.lookahead / length
        r, a = r0 + f * dr, a0 + f * da
        carrot = np.array([b[0] + r * np.cos(a), b[1] + r * np.sin(a), x[2] + f * dz])
    heading = carrot - x
    norm = float(np.linalg.norm(heading))
    speed = min(osc.max_speed, (osc.gain / kv) * float(np.linalg.norm(goal - x)))
    v_goal = heading * (speed / norm) if norm > 1e-9 else np.zeros(3)
    accel = kv * (v_goal - v)
    rows = np.abs(jac).sum(axis=1) > 1e-9
    j = jac[rows]
    pinv = j.T @ np.linalg.inv(j @ j.T + osc.damping**2 * np.eye(len(j)))
    qdd = pinv @ accel[rows] - (np.eye(len(qd)) - pinv @ j) @ (kv * qd)
    tau = sim.mass_matrix() @ qdd + sim.bias_torques() + np.array([j.damping for j in sim.scene.robot.joints]) * qd
    over = max(max(t / h if t > 0 else t / lo if t < 0 else 0.0 for t, lo, h in zip(tau, osc.low, osc.high)), 1.0)
    return tau / over


@pytest.mark.parametrize("backend", ["mujoco", "pybullet"])
def test_batched_torques_equal_one_robot_at_a_time(backend: str) -> None:
    program = compodsl.compile(SPEC)
    params = registry.get("reach_osc").schema.model_validate({"gain": 24.0})  # type: ignore[union-attr]
    worlds = ["arm3/red", "arm4/green", "arm3s/yellow", "arm3/black", "arm4/red"]
    envs = [program.make_env(w, backend) for w in worlds]
    experts = [build_expert("reach_osc", params, e.scene, e.sim) for e in envs]
    rng = np.random.default_rng(0)
    checked = 0
    for seed in range(3):
        for e, ex in zip(envs, experts, strict=True):
            e.reset(seed=seed)
            ex.reset()
        for _ in range(40):
            batch = act_all(experts)
            for ex, tau in zip(experts, batch, strict=True):
                np.testing.assert_allclose(tau, one_robot(ex.osc, ex.aim()), rtol=1e-9, atol=1e-12)
                checked += 1
            for e, tau in zip(envs, batch, strict=True):  # move on with noisy actions: varied states
                e.step((tau + rng.normal(0.0, 0.5, tau.shape)).astype(np.float32))
    assert checked == 3 * 40 * len(worlds)
    # a target at the base and one within the look-ahead take the goal itself
    osc = experts[0].osc
    x = osc.sim.site_position(osc.tip)
    for target in (osc.base.copy(), x + np.array([0.05, 0.0, 0.0])):
        np.testing.assert_allclose(osc_torques([osc], [target])[0], one_robot(osc, target), rtol=1e-9, atol=1e-12)
    for e in envs:
        e.close()


@pytest.mark.parametrize("spec", ["specs/modular/visual_manipulation.compo", "specs/modular/manipulation.compo"])
def test_act_all_equals_each_experts_own_act(spec: str) -> None:
    """Reach, push, drawer and peg experts of one spec stepped side by side:
    `act_all` over all of them gives each its own `act()` (twin envs, same seeds)."""
    from compodsl.runtime.plan import make_plan

    program = compodsl.compile(spec)
    plan = make_plan(program, "full")

    def twins() -> tuple[list, list]:  # type: ignore[type-arg]
        envs, experts = [], []
        for w in program.worlds:
            choice, env = plan.expert_for(program, w), program.make_env(w.name, "mujoco")
            env.reset(seed=7)
            ex = build_expert(choice.kind, choice.params, env.scene, env.sim)
            ex.reset()
            envs.append(env)
            experts.append(ex)
        return envs, experts

    (envs_a, experts_a), (envs_b, experts_b) = twins(), twins()
    kinds = {type(ex).__name__ for ex in experts_a}
    assert len(kinds) >= 2  # a mix of controllers in one call
    for _ in range(60):
        batch = act_all(experts_a)
        for ex, env_a, env_b, tau in zip(experts_b, envs_a, envs_b, batch, strict=True):
            own = ex.act()
            np.testing.assert_allclose(tau, own, rtol=1e-9, atol=1e-12)
            env_a.step(tau.astype(np.float32))
            env_b.step(own.astype(np.float32))
    for e in envs_a + envs_b:
        e.close()
