"""Cross-backend parity: one spec, world and seed give the same world in MuJoCo and PyBullet."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pybullet as p
import pytest
from backend_cases import REACH_COLORS, env_for

# One world per robot of the shipped Chapter 3 specs (arm3, arm3s, arm4, arm5).
ROBOT_WORLDS = [(REACH_COLORS, "arm3/red"), (REACH_COLORS, "arm3s/red"), (REACH_COLORS, "arm4/red"),
                ("specs/modular/manipulation.compo", "arm5/block")]
PLACED_WORLDS = [(REACH_COLORS, "arm4/black"), ("specs/modular/manipulation.compo", "arm3/horizontal"),
                 ("specs/modular/manipulation.compo", "arm4/vertical"), ("specs/modular/manipulation.compo", "arm5/block"),
                 ("specs/modular/visual_manipulation.compo", "arm3/peg"),
                 ("specs/modular/visual_manipulation.compo", "arm4/push")]


def pair(spec_file: str, world: str):  # type: ignore[no-untyped-def]
    return env_for(spec_file, world, "mujoco"), env_for(spec_file, world, "pybullet")


@pytest.mark.parametrize("spec_file,world", PLACED_WORLDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_same_seed_same_initial_positions(spec_file: str, world: str, seed: int) -> None:
    mj, pb = pair(spec_file, world)
    _, a = mj.reset(seed=seed)
    _, b = pb.reset(seed=seed)
    assert a["positions"] == b["positions"] and a["positions"]
    for el in mj.scene.bodies:
        np.testing.assert_allclose(mj.sim.element_position(el.name), pb.sim.element_position(el.name), atol=1e-9,
                                   err_msg=el.name)
        np.testing.assert_allclose(mj.sim.element_orientation(el.name), pb.sim.element_orientation(el.name),
                                   atol=1e-9, err_msg=el.name)


def test_a_turned_block_reads_the_same_orientation_in_both_engines() -> None:
    """`element_orientation` is (w, x, y, z) in both (PyBullet's own order is x, y, z, w)."""
    mj, pb = pair("specs/modular/manipulation.compo", "arm3/block")
    mj.reset(seed=0)
    pb.reset(seed=0)
    yaw = 0.7
    quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    adr = mj.sim.model.jnt_qposadr[mj.sim.model.body_jntadr[mj.sim.body_ids["white_block"]]]
    mj.sim.data.qpos[adr + 3:adr + 7] = quat
    mujoco.mj_forward(mj.sim.model, mj.sim.data)
    mj.sim._fresh = False  # the sim re-reads its state after a write behind its back
    uid, _ = pb.sim.links[pb.sim.root_link["white_block"]]
    pos, _ = p.getBasePositionAndOrientation(uid, physicsClientId=pb.sim.client)
    p.resetBasePositionAndOrientation(uid, pos, [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)],
                                      physicsClientId=pb.sim.client)
    pb.sim._stale()
    for env in (mj, pb):
        np.testing.assert_allclose(env.sim.element_orientation("white_block"), quat, atol=1e-9)


def planar_fk(links: list[float], q: np.ndarray) -> np.ndarray:
    """The fingertip of a planar arm by hand: an independent reference."""
    angles = np.cumsum(q)
    return np.array([np.sum(np.asarray(links) * np.cos(angles)), np.sum(np.asarray(links) * np.sin(angles)), 0.0])


@pytest.mark.parametrize("spec_file,world", ROBOT_WORLDS)
def test_fingertip_kinematics_agree_to_1e_5(spec_file: str, world: str) -> None:
    mj, pb = pair(spec_file, world)
    robot = mj.scene.robot
    assert robot is not None and robot.fingertip is not None
    links = list(robot.params.links)  # type: ignore[attr-defined]
    lo, hi = np.array([j.range for j in robot.joints]).T
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(120):
        q = rng.uniform(lo, hi)
        mj.sim.set_joint_positions(q)
        pb.sim.set_joint_positions(q)
        a, b = mj.sim.site_position(robot.fingertip), pb.sim.site_position(robot.fingertip)
        worst = max(worst, float(np.abs(a - b).max()))
        np.testing.assert_allclose(a, planar_fk(links, q), atol=1e-9)
    assert worst < 1e-5


@pytest.mark.parametrize("spec_file,world", ROBOT_WORLDS)
def test_joint_limits_and_actuator_ranges_agree(spec_file: str, world: str) -> None:
    mj, pb = pair(spec_file, world)
    m = mj.sim.model
    robot = mj.scene.robot
    assert robot is not None
    for j in robot.joints:
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j.name)
        uid, idx = pb.sim.joints[j.name]
        info = p.getJointInfo(uid, idx, physicsClientId=pb.sim.client)
        np.testing.assert_allclose(m.jnt_range[jid], [info[8], info[9]], atol=1e-12)
        assert m.jnt_range[jid][1] == pytest.approx(math.radians(robot.params.joint_range))  # type: ignore[attr-defined]
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 0], pb.action_space.low, atol=1e-6)
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], pb.action_space.high, atol=1e-6)
    np.testing.assert_allclose(m.actuator_ctrlrange, m.actuator_forcerange)
    assert mj.action_space == pb.action_space


# the arms of ROBOT_WORLDS[:3] without joint damping, and with it (the lib's arms, damping 1)
UNDAMPED_ARM_WORLDS = [("specs/modular/visual_manipulation.compo", w) for w in ("arm3/reach", "arm3s/reach", "arm4/reach")]


@pytest.mark.parametrize("spec_file,world", UNDAMPED_ARM_WORLDS + ROBOT_WORLDS[:3])
def test_free_arm_dynamics_agree(spec_file: str, world: str) -> None:
    """Away from contacts and joint limits (where the engines' constraint models
    differ) both integrate semi-implicit Euler on the same explicit inertia, and
    PyBullet applies joint damping as MuJoCo's Euler does, implicitly
    (`PybulletSim._implicit_damping`): torque-driven trajectories of damped and
    undamped arms agree closely."""
    mj, pb = pair(spec_file, world)
    mj.reset(seed=0)
    pb.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(20):
        a = rng.uniform(-0.5, 0.5, mj.action_space.shape).astype(np.float32)
        o1, r1, *_ = mj.step(a)
        o2, r2, *_ = pb.step(a)
    assert np.abs(o1["qpos"]).max() < 2.5  # no joint reached its limit
    np.testing.assert_allclose(o1["qpos"], o2["qpos"], atol=1e-4)
    np.testing.assert_allclose(o1["ee_vel"], o2["ee_vel"], atol=1e-3)
    assert r1 == pytest.approx(r2, abs=1e-4)


@pytest.mark.parametrize("spec_file,world", ROBOT_WORLDS[:2])
def test_fingertip_jacobians_agree(spec_file: str, world: str) -> None:
    mj, pb = pair(spec_file, world)
    tip = mj.scene.robot.fingertip  # type: ignore[union-attr]
    q = np.array([0.3, -0.5, 0.9])
    mj.sim.set_joint_positions(q)
    pb.sim.set_joint_positions(q)
    np.testing.assert_allclose(mj.sim.site_jacobian(tip), pb.sim.site_jacobian(tip), atol=1e-6)


def block_in_the_arms_sweep(spec_file: str, world: str, backend: str):  # type: ignore[no-untyped-def]
    """The world's env with its `white_block` 0.3 m out at 0.4 rad, in the sweep of a
    first joint driven at +2 N m, and the block's start position."""
    from compodsl.scene import InitialState

    env = env_for(spec_file, world, backend)
    env.reset(seed=0)
    env.sim.reset(InitialState({"white_block": (0.3 * math.cos(0.4), 0.3 * math.sin(0.4), 0.05),
                                "red_goal": (0.0, 0.8, 0.0)}))
    return env, env.sim.element_position("white_block")


SWEEP = np.array([2.0, 0.0, 0.0], dtype=np.float32)


@pytest.mark.parametrize("backend", ("mujoco", "pybullet"))
def test_the_arm_pushes_free_blocks_and_passes_over_fixed_ones(backend: str) -> None:
    env, p0 = block_in_the_arms_sweep("specs/modular/manipulation.compo", "arm3/block", backend)
    for _ in range(20):
        env.step(SWEEP)
    assert np.linalg.norm(env.sim.element_position("white_block")[:2] - p0[:2]) > 0.1
    reach = env_for(REACH_COLORS, "arm3/red", backend)
    _, info = reach.reset(seed=0)
    for _ in range(30):
        reach.step(np.array([2.0, -2.0, 2.0], dtype=np.float32))
    for name, pos in info["positions"].items():
        np.testing.assert_allclose(reach.sim.element_position(name), pos, atol=1e-12)
    if backend == "mujoco":
        assert reach.sim.data.ncon == 0  # no contact with fixed blocks or the floor


@pytest.mark.parametrize("backend", ["mujoco", "pybullet"])
def test_a_block_that_does_not_rotate_slides_level_and_stops(backend: str) -> None:
    """visual_manipulation's block (`rotate = false`: a planar joint) keeps its yaw and
    height when the arm strikes it, moves, and comes to rest by its damping; it never
    touches the floor it slides over."""
    env, p0 = block_in_the_arms_sweep("specs/modular/visual_manipulation.compo", "arm3/push", backend)
    for _ in range(15):
        env.step(SWEEP)
        np.testing.assert_allclose(env.sim.element_orientation("white_block"), [1.0, 0.0, 0.0, 0.0], atol=1e-9)
        assert env.sim.element_position("white_block")[2] == pytest.approx(0.05, abs=1e-9)
    moved = env.sim.element_position("white_block")
    assert np.linalg.norm(moved[:2] - p0[:2]) > 0.1
    for _ in range(45):  # the arm brakes; the block slides on alone and stops
        env.step(np.clip(-1.0 * env.sim.qvel(), -2.0, 2.0).astype(np.float32))
    a = env.sim.element_position("white_block")
    env.step(np.array([0.0, 0.0, 0.0], dtype=np.float32))
    assert np.linalg.norm(env.sim.element_position("white_block")[:2] - a[:2]) < 1e-3
    if backend == "mujoco":
        m, d = env.sim.model, env.sim.data
        ground = {g for g in range(m.ngeom) if m.geom(g).name.endswith("ground/geom")}
        assert not any({int(d.contact[i].geom1), int(d.contact[i].geom2)} & ground for i in range(d.ncon))


SERVO_SPEC = """compodsl 1

robot servo_arm = planar_arm(links = [0.4, 0.4], control = "position", torque_limit = 5.0, joint_range = 170)
element ground = floor(size = [4, 4])
element goal = target(size = 0.1, place = [0.5, 0.5, 0])
scene s { ground goal gravity = 0 timestep = 0.01 }
observation state { intrinsic qpos = joint_positions() intrinsic qvel = joint_velocities() }
dov robot { servo_arm }
dov task { goal = reach(target = goal) }
universe u = robot * task { scene = s observe = state horizon = 50 control_dt = 0.05 }
"""


def test_position_servos_track_their_targets_alike(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import compodsl
    from compodsl.envs import make_env

    f = tmp_path / "servo.compo"
    f.write_text(SERVO_SPEC)
    spec = compodsl.load(f)
    mj, pb = (make_env(spec, "servo_arm/goal", b) for b in ("mujoco", "pybullet"))
    assert mj.action_space == pb.action_space
    assert float(mj.action_space.high[0]) == pytest.approx(math.radians(170))
    target = np.array([0.6, -0.4], dtype=np.float32)
    for env in (mj, pb):
        env.reset(seed=0)
        for _ in range(50):
            obs, *_ = env.step(target)
        np.testing.assert_allclose(obs["qpos"], target, atol=0.02)
    mj.reset(seed=0)
    pb.reset(seed=0)
    for _ in range(5):
        o1, *_ = mj.step(target)
        o2, *_ = pb.step(target)
    np.testing.assert_allclose(o1["qpos"], o2["qpos"], atol=1e-3)


@pytest.mark.parametrize("spec_file,world", ROBOT_WORLDS)
def test_core_planar_kinematics_equal_both_engines(spec_file: str, world: str) -> None:
    """The batch steppers' fingertip (core planar kinematics) against each engine's own."""
    from compodsl.scene import planar_chain

    mj, pb = pair(spec_file, world)
    chain = planar_chain(mj.scene.robot)
    assert chain is not None
    tip = mj.scene.robot.fingertip  # type: ignore[union-attr]
    rng = np.random.default_rng(2)
    for _ in range(100):
        q = rng.uniform(-3, 3, len(chain.offsets))
        qd = rng.uniform(-2, 2, len(chain.offsets))
        pos, vel = chain.tip(q[None], qd[None])
        # a single env's form of the same kinematics, on Python floats (PyBullet's live fingertip)
        np.testing.assert_allclose(chain.fingertip(q.tolist(), qd.tolist()), np.concatenate([pos[0], vel[0]]),
                                   atol=1e-12)
        for env in (mj, pb):
            env.reset(seed=0)
            env.sim.set_joint_positions(q)
            np.testing.assert_allclose(pos[0], env.sim.site_position(tip), atol=1e-6)
        np.testing.assert_allclose(vel[0], mj.sim.site_jacobian(tip) @ qd, atol=1e-9)


@pytest.mark.parametrize("layout", ["joined", "separate", "rows of a larger buffer"])
def test_joint_arrays_write_each_world_into_its_padded_row(layout: str) -> None:
    """Angles then velocities of worlds with 2, 3 and 1 joints land in their
    rows of the padded arrays, whatever the layout; padding stays zero."""
    from compodsl.backend import joint_arrays

    counts = [2, 3, 1]
    if layout == "joined":
        outputs = {}  # the batch allocates one buffer for both
    elif layout == "separate":
        outputs = {"joint_positions": np.zeros((3, 3)), "joint_velocities": np.zeros((3, 3))}
    else:
        both = np.zeros((2, 5, 3))  # the env's buffer for 5 worlds; this batch owns rows 1..3
        outputs = {"joint_positions": both[0, 1:4], "joint_velocities": both[1, 1:4]}
    joints = joint_arrays(outputs, counts, "test")
    assert joints.joined == (layout != "separate")
    angles, velocities = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [-1.0, -2.0, -3.0, -4.0, -5.0, -6.0]
    joints.write(angles + velocities)
    expect = np.array([[1, 2, 0], [3, 4, 5], [6, 0, 0]], dtype=float)
    np.testing.assert_array_equal(joints.q, expect)
    np.testing.assert_array_equal(joints.qd, -expect)
    if layout == "rows of a larger buffer":
        assert not both[:, [0, 4]].any()  # rows outside the batch untouched


@pytest.mark.parametrize("layout", ["separate arrays", "one buffer per pair"])
def test_padded_planar_batch_equals_each_chain(layout: str) -> None:
    """One PlanarBatch over arms of 3, 4 and 5 links (padded to 5 columns) gives
    each arm's own planar kinematics, and the engines' fingertips, whether it
    reads and writes its arrays one call each or both halves of a pair at once."""
    from compodsl.scene import PlanarBatch, planar_chain

    envs = [pair(f, w)[0] for f, w in ROBOT_WORLDS]
    chains = [planar_chain(e.scene.robot) for e in envs]
    assert all(c is not None for c in chains)
    width = max(len(c.offsets) for c in chains if c is not None)
    batch = PlanarBatch([c for c in chains if c is not None], width)
    rng = np.random.default_rng(5)
    k = len(envs)
    joints, tips = np.zeros((2, k, width)), np.full((2, k, 3), np.nan)
    if layout == "one buffer per pair":
        (q, qd), (pos, vel) = joints, tips
    else:
        q, qd, pos, vel = joints[0].copy(), joints[1].copy(), tips[0].copy(), tips[1].copy()
    for j, c in enumerate(chains):
        assert c is not None
        q[j, :len(c.offsets)] = rng.uniform(-3, 3, len(c.offsets))
        qd[j, :len(c.offsets)] = rng.uniform(-2, 2, len(c.offsets))
    batch.start(q, qd, pos, vel)
    assert len(batch._inputs) == len(batch._outputs) == (1 if layout == "one buffer per pair" else 2)
    batch.write()
    for j, (c, env) in enumerate(zip(chains, envs, strict=True)):
        assert c is not None
        n = len(c.offsets)
        p_ref, v_ref = c.tip(q[j:j + 1, :n], qd[j:j + 1, :n])
        np.testing.assert_allclose(pos[j], p_ref[0], atol=1e-12)
        np.testing.assert_allclose(vel[j], v_ref[0], atol=1e-12)
        env.reset(seed=0)
        env.sim.set_joint_positions(q[j, :n])
        tip = env.scene.robot.fingertip  # type: ignore[union-attr]
        np.testing.assert_allclose(pos[j], env.sim.site_position(tip), atol=1e-6)
        np.testing.assert_allclose(vel[j], env.sim.site_jacobian(tip) @ qd[j, :n], atol=1e-9)


@pytest.mark.parametrize("layout", ["separate arrays", "one buffer per pair"])
def test_planar_batch_with_bent_links_and_an_offset_base(layout: str) -> None:
    """Links with a sideways component (phi != 0), a base off the origin, and
    a base at it: the batch's exponential form equals the plain cos/sin sums."""
    from compodsl.scene import PlanarBatch, PlanarChain

    chains = [PlanarChain(np.array([0.3, -0.2, 0.1]), np.array([[0.4, 0.1, 0.0], [0.0, -0.3, 0.05], [0.2, 0.2, 0.0]])),
              PlanarChain(np.zeros(3), np.array([[0.5, 0.0, 0.0], [0.25, 0.0, 0.0]]))]
    rng = np.random.default_rng(11)
    k, width = len(chains), 3
    joints, tips = np.zeros((2, k, width)), np.full((2, k, 3), np.nan)
    if layout == "one buffer per pair":
        (q, qd), (pos, vel) = joints, tips
    else:
        q, qd, pos, vel = joints[0].copy(), joints[1].copy(), tips[0].copy(), tips[1].copy()
    batch = PlanarBatch(chains, width)
    batch.start(q, qd, pos, vel)
    for _ in range(3):  # the buffers are reused step after step
        for j, c in enumerate(chains):
            n = len(c.offsets)
            q[j, :n], qd[j, :n] = rng.uniform(-3, 3, n), rng.uniform(-2, 2, n)
        batch.write()
        for j, c in enumerate(chains):
            n = len(c.offsets)
            p_ref, v_ref = c.tip(q[j:j + 1, :n], qd[j:j + 1, :n])
            np.testing.assert_allclose(pos[j], p_ref[0], atol=1e-12)
            np.testing.assert_allclose(vel[j], v_ref[0], atol=1e-12)


def test_planar_batch_of_a_diverged_world_writes_nan_silently() -> None:
    """A NaN joint angle gives that world a NaN fingertip (the batch reports
    the fault) with no numpy warning, and leaves the other worlds exact."""
    import warnings

    from compodsl.scene import PlanarBatch, PlanarChain

    chain = PlanarChain(np.zeros(3), np.array([[0.4, 0.0, 0.0], [0.4, 0.0, 0.0]]))
    joints, tips = np.zeros((2, 2, 2)), np.zeros((2, 2, 3))
    batch = PlanarBatch([chain, chain], 2)
    batch.start(joints[0], joints[1], tips[0], tips[1])
    joints[0, 0, 1] = np.nan
    joints[0, 1] = [0.5, -0.25]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        batch.write(finite=False)
    assert np.isnan(tips[0, 0, :2]).all()
    np.testing.assert_allclose(tips[0, 1], chain.tip(joints[0, 1:], joints[1, 1:])[0][0], atol=1e-12)


DAMPED_SPEC = """compodsl 1

robot arm3 = planar_arm(links = [0.4, 0.4, 0.4], damping = 1.0)
robot arm4 = planar_arm(links = [0.3, 0.3, 0.3, 0.3], damping = 1.0)
element ground = floor(size = [4, 4])
element goal = target(size = 0.1, place = [0.5, 0.5, 0])
scene s { ground goal gravity = 0 timestep = 0.01 }
observation state { intrinsic qpos = joint_positions() intrinsic qvel = joint_velocities() }
dov robot { arm3 arm4 }
dov task { goal = reach(target = goal) }
universe u = robot * task { scene = s observe = state horizon = 50 control_dt = 0.05 }
"""


@pytest.mark.parametrize("world", ["arm3/goal", "arm4/goal"])
def test_damped_arms_move_alike(tmp_path, world: str) -> None:  # type: ignore[no-untyped-def]
    """Joint damping (the GPS fork's arms) through a torque pulse and the coast after it:
    MuJoCo's Euler integrates it implicitly, and PyBullet, whose own joint damping is
    explicit, gets MuJoCo's implicit damping torque before every physics step
    (`PybulletSim._implicit_damping`), so the two agree to rounding. Bullet's own
    damping, even in calls of a third of a physics step, was 0.05 rad/s off (session 21)."""
    import compodsl
    from compodsl.envs import make_env

    f = tmp_path / "damped.compo"
    f.write_text(DAMPED_SPEC)
    spec = compodsl.load(f)
    mj, pb = (make_env(spec, world, b) for b in ("mujoco", "pybullet"))
    assert pb.sim.calls == 5  # type: ignore[attr-defined]  # one stepSimulation per physics step
    motion = []
    for env in (mj, pb):
        env.reset(seed=3)
        rows = []
        for t in range(40):
            obs, *_ = env.step(np.full(env.action_space.shape, 1.0 if t < 10 else 0.0, dtype=np.float32))
            rows.append(np.concatenate([obs["qpos"], obs["qvel"]]))
        motion.append(np.array(rows))
    assert np.abs(motion[0]).max() > 0.5  # the pulse moved the arm
    np.testing.assert_allclose(motion[1], motion[0], atol=1e-9)
