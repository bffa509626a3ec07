"""The reach expert reaches every target of reach_positions on both backends.

A target outside an arm's reach (blocks are placed in [-1, 1]^2, arm3s
reaches 1.2 m) cannot be touched; there the expert must stop at the
workspace edge, so the bound is the gap plus the same tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest
from reach_helpers import expert_episode

import compodsl
from compodsl import registry
from compodsl.errors import CompoError
from compodsl.runtime.experts import EXPERTS, _scale_into, build_expert

SPEC = "specs/modular/reach_positions.compo"
TOLERANCE = 0.03


@pytest.fixture(scope="module")
def program() -> compodsl.program.Program:
    return compodsl.compile(SPEC)


@pytest.mark.parametrize("backend", ["mujoco", "pybullet"])
def test_reach_expert_reaches_every_target(program: compodsl.program.Program, backend: str) -> None:
    schema = registry.get("reach_osc")
    assert schema is not None
    params = schema.schema.model_validate({"gain": 8.0})
    worst = []
    for world in program.worlds:
        env = program.make_env(world, backend)
        expert = build_expert("reach_osc", params, env.scene, env.sim)
        for seed in range(2):
            dists, gap = expert_episode(env, expert, 100 + seed)
            final = float(np.mean(dists[-5:]))
            worst.append(final - gap)
            assert final <= gap + TOLERANCE, (world.name, seed, final, gap)
        env.close()
    assert len(worst) == 2 * len(program.worlds)


@pytest.mark.parametrize("backend", ["mujoco", "pybullet"])
def test_the_controller_compensates_joint_damping(program: compodsl.program.Program, backend: str) -> None:
    """tau = M qdd + bias + D qd: a damped arm (the spec's arms, damping 1) gets its
    joints' damping torque on top of what the same controller without it commands."""
    from dataclasses import replace

    from compodsl.runtime.experts import controller, osc_torques

    env = program.make_env(program.world("arm3/red"), backend)
    env.reset(seed=0)
    env.sim.set_joint_positions([0.3, -0.4, 0.5])
    for _ in range(2):  # a little motion, well inside the torque limits
        env.step(np.array([0.2, -0.1, 0.1], dtype=np.float32))
    damped = controller(env.scene, env.sim, 8.0, 0.05)
    assert damped.damped and np.all(damped.joint_damping == 1.0)
    undamped = replace(damped, joint_damping=None)
    target = env.sim.site_position(env.scene.robot.fingertip) + np.array([0.02, 0.0, 0.0])
    [with_d], [without_d] = osc_torques([damped], [target]), osc_torques([undamped], [target])
    assert np.abs(with_d).max() < 2.0  # not scaled into the limits
    qd = env.sim.qvel()
    assert np.abs(qd).max() > 0.01
    np.testing.assert_allclose(with_d - without_d, 1.0 * qd, atol=1e-9)
    env.close()


def test_torques_are_scaled_not_clipped() -> None:
    low, high = np.array([-2.0, -2.0]), np.array([2.0, 2.0])
    tau = _scale_into(np.array([4.0, -1.0]), low, high)
    assert np.allclose(tau, [2.0, -0.5])  # direction kept
    assert np.allclose(_scale_into(np.array([1.0, -1.0]), low, high), [1.0, -1.0])


def test_experts_attach_to_vocabulary_kinds() -> None:
    for name in ("reach_osc", "push_waypoints", "drawer_waypoints"):
        kind = registry.get(name)
        assert kind is not None and kind.impls["runtime"] is EXPERTS[name]


def test_unimplemented_expert_is_a_diagnostic(program: compodsl.program.Program) -> None:
    env = program.make_env("arm3/red", "mujoco")
    with pytest.raises(CompoError, match="no runtime implementation"):
        build_expert("pour_demo", None, env.scene, env.sim)
    env.close()
