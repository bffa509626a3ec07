"""The push expert's geometry (compodsl/runtime/experts.py, `PushExpert`): where the
fingertip pushes a box so the force passes through its centre, its path round the
block, and the null-space term that keeps the links off it."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

import compodsl
from compodsl.runtime.experts import PushExpert, _clear, _round, _yaw, build_expert, link_clearance
from compodsl.runtime.plan import make_plan

os.environ.setdefault("MUJOCO_GL", "egl")


def push_world(spec: str, world: str, seed: int) -> tuple[Any, Any, Callable[[], PushExpert]]:
    """A world's mujoco env reset to `seed`, its expert choice, and a factory of fresh push experts on it."""
    program = compodsl.compile(spec)
    choice = make_plan(program, "quick").expert_for(program, program.world(world))
    env = program.make_env(world, "mujoco")
    env.reset(seed=seed)

    def new_expert() -> PushExpert:
        ex = build_expert(choice.kind, choice.params, env.scene, env.sim)
        assert isinstance(ex, PushExpert)
        return ex

    return env, choice, new_expert


@pytest.fixture(scope="module")
def expert() -> Iterator[PushExpert]:
    env, _, new_expert = push_world("specs/modular/manipulation.compo", "arm4/block", 11)
    yield new_expert()
    env.close()


def _rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def test_contact_on_the_face_the_ray_leaves_by(expert: PushExpert) -> None:
    h, r = expert.half, expert.radius
    assert h == pytest.approx(0.05) and r == pytest.approx(0.04)  # the spec's 0.1 m block, the links' radius
    block = np.array([0.3, 0.5])
    point, normal = expert.contact(block, 0.0, np.array([1.0, 0.0]))
    np.testing.assert_allclose(point, block + [-(h + r), 0.0])
    np.testing.assert_allclose(normal, [-1.0, 0.0])
    d = np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    point, normal = expert.contact(block, 0.0, d)
    np.testing.assert_allclose(point, block + [-h - r, -h * math.tan(math.radians(30))], atol=1e-12)
    point, normal = expert.contact(block, 0.0, np.array([0.2, 1.0]) / math.hypot(0.2, 1.0))
    np.testing.assert_allclose(normal, [0.0, -1.0])  # steeper than 45 degrees: the bottom face


@pytest.mark.parametrize("yaw", [0.0, 0.4, -1.2, 2.9])
def test_push_line_passes_through_the_centre_whatever_the_yaw(expert: PushExpert, yaw: float) -> None:
    block = np.array([-0.2, 0.6])
    for angle in np.linspace(-math.pi, math.pi, 17):
        d = np.array([math.cos(angle), math.sin(angle)])
        point, normal = expert.contact(block, yaw, d)
        touch = point - expert.radius * normal  # where the tip meets the face
        rel = touch - block
        assert abs(rel[0] * d[1] - rel[1] * d[0]) < 1e-9  # on the line through the centre along d
        assert rel @ d < 0  # behind the centre
        local = _rot(-yaw) @ rel
        assert max(abs(local)) == pytest.approx(expert.half)  # on the box's boundary
        # turning the block and the push together turns the answer with them
        p0, _ = expert.contact(np.zeros(2), 0.0, _rot(-yaw) @ d)
        np.testing.assert_allclose(point, block + _rot(yaw) @ p0, atol=1e-12)


def test_yaw_of_quaternions() -> None:
    for a in (0.0, 0.3, -2.0, 3.1):
        assert _yaw(np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])) == pytest.approx(a)


def test_round_the_block_through_the_base_side() -> None:
    block, outward = np.array([0.0, 0.5]), np.array([0.0, 1.0])  # the base is below, at the origin
    tip, to = np.array([0.2, 0.5]), np.array([-0.2, 0.5])  # from its right to its left
    ring = 0.2
    path, at = [], tip
    for _ in range(8):
        at = _round(block, at, to, ring, outward)
        path.append(at)
        if np.allclose(at, to):
            break
    assert np.allclose(path[-1], to)
    assert all(p[1] <= block[1] + 1e-9 for p in path)  # never over the far side
    assert all(_clear(a, b, block, ring * math.cos(math.pi / 8) - 1e-9) for a, b in zip([tip, *path], path))


def test_links_are_pushed_away_from_the_block(expert: PushExpert) -> None:
    """A folded arm with an elbow near the block: a small step along the clearance term
    increases the nearest link point's distance to the block."""
    chain = expert.chain
    assert chain is not None
    q = np.array([0.9, 1.6, 1.6, 1.0])
    elbow = chain.joints(q.tolist())[2]
    block = elbow + complex(0.08, 0.05)

    def nearest(q: list[float]) -> float:
        pts = chain.joints(q)
        return min(abs(pts[j] + f * (pts[j + 1] - pts[j]) - block)
                   for j in range(len(q)) for f in (0.25, 0.5, 0.75) if abs(pts[j + 1] - pts[-1]) > 0.15)

    gen = link_clearance(chain, q.tolist(), block, expert.CLEARANCE, expert.REPULSION)
    assert np.abs(gen).max() > 0
    assert nearest((q + 1e-3 * gen / np.abs(gen).max()).tolist()) > nearest(q.tolist())


def test_the_push_expert_acts_on_the_state_alone() -> None:
    """A policy regresses the expert's actions from what it observes, so the expert may not
    remember its phase: at every state of an episode a fresh expert aims where the running
    one does (a phase flag kept while pushing fails this as soon as the push begins)."""
    env, choice, new_expert = push_world("specs/modular/visual_manipulation.compo", "arm4/push", 1011)
    running = new_expert()
    running.reset()
    start = env.sim.element_position("white_block").copy()
    pushes = 0
    for _ in range(60):
        aim = running.aim()
        fresh = new_expert()
        np.testing.assert_allclose(fresh.aim(), aim)
        assert fresh.osc.max_speed == running.osc.max_speed
        pushes += running.osc.max_speed != choice.params.speed
        env.step(running.act().astype(np.float32))
    assert pushes >= 5  # the episode got to pushing
    assert np.linalg.norm(env.sim.element_position("white_block") - start) > 0.05
    env.close()
