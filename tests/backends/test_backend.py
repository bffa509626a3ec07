"""Backend protocol: plugin discovery, capability matrix, diagnostics, export, golden MJCF, rendering."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import numpy as np
import pytest
from backend_cases import BACKENDS, REACH_COLORS, ROOT, env_for, load

import compodsl
from compodsl import backend as backends
from compodsl import registry
from compodsl.envs import make_env
from compodsl.errors import BackendError
from compodsl.images import contrast
from compodsl.scene import lower

GOLDEN = Path(__file__).parent / "golden" / "reach_colors_arm3_red.xml"


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run([sys.executable, "-m", "compodsl", *args], capture_output=True, text=True, cwd=ROOT, env=env)


HEADLESS_RENDER = """
import os, numpy as np, compodsl
from compodsl.envs import make_env
env = make_env(compodsl.load("specs/modular/reach_colors.compo"), "arm3/red", "mujoco")
obs, _ = env.reset(seed=0)
print(os.environ["MUJOCO_GL"], int(np.asarray(obs["image"]).max()))
"""


def test_mujoco_renders_without_a_display_or_mujoco_gl() -> None:
    """A new user on a server (no DISPLAY, no MUJOCO_GL): the backend chooses EGL itself,
    so the first image renders instead of failing in GLFW (session 22)."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")}
    r = subprocess.run([sys.executable, "-c", HEADLESS_RENDER], capture_output=True, text=True, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    gl, brightest = r.stdout.split()
    assert gl == "egl" and int(brightest) > 100


def test_plugins_are_discovered_through_entry_points() -> None:
    assert {"mujoco", "pybullet"} <= set(backends.available())
    for name in BACKENDS:
        b = backends.get_backend(name)
        assert b.name == name and isinstance(b, backends.Backend)


def test_a_plugin_that_fails_to_import_is_a_diagnostic(monkeypatch: pytest.MonkeyPatch) -> None:
    broken = EntryPoint(name="broken", value="compodsl_no_such_module:Backend", group=backends.GROUP)
    monkeypatch.setattr(backends, "entry_points", lambda group: [broken])
    with pytest.raises(BackendError) as e:
        backends.get_backend("broken")
    d = e.value.first
    assert d.code == "E411" and "`broken`" in d.message and "ModuleNotFoundError" in d.message and d.hint


def test_an_unknown_backend_suggests_the_installed_ones() -> None:
    with pytest.raises(BackendError) as e:
        backends.get_backend("mujocco")
    assert e.value.first.code == "E410" and "mujoco" in (e.value.first.hint or "")


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_registered_kind_is_implemented_or_declared_unsupported(backend: str) -> None:
    from compodsl.scene import LOWERINGS

    caps = backends.get_backend(backend).capabilities
    for kind in registry.kinds("robot", "element", "camera"):
        assert kind.name in caps.elements, f"{backend} says nothing about `{kind.name}`"
        if caps.supports(kind.name):
            assert kind.name in LOWERINGS, f"{backend} claims `{kind.name}` but the core cannot lower it"
        else:
            assert caps.reason(kind.name)


SPEC_WITH_KUKA = """compodsl 1

element ground = floor(size = [4, 4])
robot kuka = kuka_iiwa()
scene bin { ground kuka gravity = 0 timestep = 0.01 }
observation state { intrinsic qpos = joint_positions() }
dov task { t = reach(target = ground) }
universe u = task { scene = bin observe = state }
"""


@pytest.mark.parametrize("backend", BACKENDS)
def test_unsupported_kind_is_a_diagnostic_naming_backend_and_span(backend: str, tmp_path: Path) -> None:
    f = tmp_path / "kuka.compo"
    f.write_text(SPEC_WITH_KUKA)
    spec = compodsl.load(f)
    with pytest.raises(BackendError) as e:
        make_env(spec, "t", backend)
    d = e.value.first
    assert d.code == "E420" and f"`{backend}`" in d.message and "kuka_iiwa" in d.message
    assert d.span is not None and d.span.line == 4 and d.span.file.endswith("kuka.compo")
    out = cli("export", str(f), "--backend", backend, "-o", str(tmp_path / "out"))
    assert out.returncode == 1 and "E420" in out.stderr and ":4:1:" in out.stderr and "Traceback" not in out.stderr


def test_an_observation_the_task_cannot_give_points_at_its_field(tmp_path: Path) -> None:
    """`object_position()` reads the task's moved object; a reach task moves none. The reader
    knows only the world, so the error takes the field's line (it had no location)."""
    f = tmp_path / "reach.compo"
    f.write_text(SPEC_WITH_KUKA.replace("robot kuka = kuka_iiwa()", "robot arm = planar_arm(links = [0.5, 0.5])")
                 .replace("ground kuka", "ground arm")
                 .replace("qpos = joint_positions() }", "qpos = joint_positions()\n  extrinsic o = object_position() }"))
    with pytest.raises(compodsl.CompoError) as e:
        make_env(compodsl.load(f), "t", "mujoco")
    d = e.value.first
    assert d.code == "E442" and "`reach`" in d.message and "`t`" in d.message
    assert d.span is not None and d.span.line == 7 and d.span.file.endswith("reach.compo")


def test_mujoco_compile_error_points_at_the_spec_line(tmp_path: Path) -> None:
    f = tmp_path / "tiny.compo"
    f.write_text(SPEC_WITH_KUKA.replace("robot kuka = kuka_iiwa()",
                                        "element speck = block(size = 0.0000001, free = true, mass = 0.0000000001)")
                 .replace("ground kuka", "ground speck"))
    with pytest.raises(BackendError) as e:
        make_env(compodsl.load(f), "t", "mujoco")
    d = e.value.first
    assert d.code == "E430" and "mjMINVAL" in d.message and d.span is not None and d.span.line == 4


def test_hierarchical_names_and_span_table(reach_colors: compodsl.ir.Spec) -> None:
    scene = lower(reach_colors, "arm3/red")
    assert scene.element("red_block").path == "arm3/red/red_block"
    assert "arm3/red/arm3/joint0" in scene.spans
    # reach_colors declares its arms in its robot DoV; reach_positions names the library's
    assert scene.span_of("arm3/red/arm3/link2/geom").file.endswith("reach_colors.compo")  # type: ignore[union-attr]
    by_name = lower(compodsl.load("specs/modular/reach_positions.compo"), "arm3/red")
    assert by_name.span_of("arm3/red/arm3/link2/geom").file.endswith("arms.compo")  # type: ignore[union-attr]
    m = env_for(REACH_COLORS, "arm3/red", "mujoco").sim.model
    assert {m.body(i).name for i in range(m.nbody)} >= {"arm3/red/red_block", "arm3/red/arm3/link0"}


def test_exported_mjcf_loads_with_mujoco_alone(tmp_path: Path) -> None:
    out = cli("export", REACH_COLORS, "--backend", "mujoco", "-o", str(tmp_path))
    assert out.returncode == 0, out.stderr
    files = sorted(tmp_path.glob("*.xml"))
    assert len(files) == 12
    code = ("import mujoco, sys\n"
            "for f in sys.argv[1:]:\n"
            "    m = mujoco.MjModel.from_xml_path(f); assert m.nu >= 3 and m.nsite == 1, f\n"
            "print('ok', len(sys.argv) - 1)")
    r = subprocess.run([sys.executable, "-c", code, *map(str, files)], capture_output=True, text=True)
    assert r.returncode == 0 and "ok 12" in r.stdout, r.stderr


def test_pybullet_banner_stays_out_of_the_output(tmp_path: Path) -> None:
    """PyBullet's C-level "build time" banner reaches neither stdout nor stderr,
    with both streams pipes (where C buffers a printf until exit)."""
    r = subprocess.run([sys.executable, "-c", "import compodsl_pybullet, sys; print('ok'); print('e', file=sys.stderr)"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout == "ok\n" and r.stderr == "e\n", (r.stdout, r.stderr)
    out = cli("export", REACH_COLORS, "--backend", "pybullet", "--world", "arm3/red", "-o", str(tmp_path))
    assert out.returncode == 0 and "build time" not in out.stdout + out.stderr, out.stdout + out.stderr
    assert all(Path(line).exists() for line in out.stdout.splitlines())


def test_exported_urdf_loads_with_pybullet_alone(tmp_path: Path) -> None:
    out = cli("export", "specs/modular/visual_manipulation.compo", "--backend", "pybullet", "--world", "arm3/peg",
              "--world", "arm4/push", "-o", str(tmp_path))
    assert out.returncode == 0, out.stderr
    files = sorted(tmp_path.glob("*.urdf"))
    assert len(list(tmp_path.glob("*__scene.json"))) == 2
    # arm3/peg: floor, hole, arm with the peg welded on; arm4/push: floor, block, goal, arm
    assert len(files) == 7
    assert "arm3/peg/tip_peg/tip" in (tmp_path / "arm3_peg__arm3.urdf").read_text()
    named = {m for f in files for m in re.findall(r'<mesh filename="([^"]+)"', f.read_text())}
    assert named and named == {p.name for p in tmp_path.glob("*.obj")}  # each arm link's and the peg's visual
    code = ("import pybullet as p, sys\n"
            "c = p.connect(p.DIRECT)\n"
            "for f in sys.argv[1:]:\n"
            "    assert p.loadURDF(f, flags=p.URDF_USE_INERTIA_FROM_FILE) >= 0, f\n"
            "print('ok', p.getNumBodies())")
    r = subprocess.run([sys.executable, "-c", code, *map(str, files)], capture_output=True, text=True)
    assert r.returncode == 0 and f"ok {len(files)}" in r.stdout, r.stderr
    # the scene manifest rebuilds the world with PyBullet alone
    import json

    manifest = json.loads((tmp_path / "arm3_peg__scene.json").read_text())
    assert manifest["numSubSteps"] == 5 and len(manifest["bodies"]) == 3
    code = ("import json, os, pybullet as p, sys\n"
            "m = json.load(open(sys.argv[1])); d = os.path.dirname(sys.argv[1]); p.connect(p.DIRECT)\n"
            "ids = [p.loadURDF(os.path.join(d, b['urdf']), b['basePosition'], b['baseOrientation'],\n"
            "       useFixedBase=b['useFixedBase'], flags=p.URDF_USE_INERTIA_FROM_FILE) for b in m['bodies']]\n"
            "p.setGravity(*m['gravity']); p.stepSimulation(); print('ok', len(ids))")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "arm3_peg__scene.json")], capture_output=True,
                       text=True)
    assert r.returncode == 0 and "ok 3" in r.stdout, r.stderr
    assert manifest["callsPerControlStep"] == 1  # undamped: one call, Bullet's substeps within it


REBUILD = """
import json, os, sys, numpy as np, pybullet as p
m = json.load(open(sys.argv[1])); d = os.path.dirname(sys.argv[1])
p.connect(p.DIRECT)
p.setGravity(*m["gravity"])
p.setPhysicsEngineParameter(fixedTimeStep=m["fixedTimeStep"], numSubSteps=m["numSubSteps"])
ids = {}
for b in m["bodies"]:
    uid = ids[b["element"]] = p.loadURDF(os.path.join(d, b["urdf"]), b["basePosition"], b["baseOrientation"],
                                        useFixedBase=b["useFixedBase"], flags=p.URDF_USE_INERTIA_FROM_FILE)
    a = b["after_load"]
    p.changeDynamics(uid, -1, linearDamping=a["linearDamping"], angularDamping=a["angularDamping"])
    for link, set_up in a["links"].items():
        p.changeDynamics(uid, int(link), lateralFriction=set_up["lateralFriction"])
        p.setCollisionFilterGroupMask(uid, int(link), set_up["collisionFilterGroup"], set_up["collisionFilterMask"])
    for j in a["velocityMotorsOff"]:
        p.setJointMotorControl2(uid, j, p.VELOCITY_CONTROL, force=0)
    for j in a["jointDampingOff"]:
        p.changeDynamics(uid, j, jointDamping=0)
arm = ids[sys.argv[2]]
arm_body = next(b for b in m["bodies"] if b["element"] == sys.argv[2])
joints = arm_body["after_load"]["velocityMotorsOff"]
damped = [(ids[b["element"]], b["implicitDamping"]) for b in m["bodies"] if "implicitDamping" in b]
servo = arm_body.get("positionServo")

def actuation(ctrl):  # the control as torques: itself, or the servos' PD force towards it as a target
    if servo is None:
        return ctrl
    st = p.getJointStates(arm, servo["joints"]); q, qd = np.array([s[0] for s in st]), np.array([s[1] for s in st])
    target = np.clip(ctrl, *np.array(servo["targetRange"]).T)
    return np.clip(np.array(servo["kp"]) * (target - q) - np.array(servo["kv"]) * qd, *np.array(servo["forceRange"]).T)

def torques(uid, js, applied, dmp):  # the damping torque at the step's end velocity, as MuJoCo's Euler has it
    st = p.getJointStates(uid, js); q, v = [s[0] for s in st], np.array([s[1] for s in st])
    mass, bias = np.array(p.calculateMassMatrix(uid, q)), np.array(p.calculateInverseDynamics(uid, q, list(v), [0.0] * len(q)))
    acc = np.linalg.solve(mass + m["fixedTimeStep"] * np.diag(dmp), applied - bias - dmp * v)
    return applied - dmp * (v + m["fixedTimeStep"] * acc)

for _ in range(20):
    for _ in range(m["callsPerControlStep"]):  # Bullet clears torques after every call
        forces = {arm: actuation(np.full(len(joints), 0.5))}
        for uid, dmp in damped:
            forces[uid] = torques(uid, dmp["joints"], forces.get(uid, np.zeros(len(dmp["joints"]))), np.array(dmp["damping"]))
        for uid, f in forces.items():
            js = joints if uid == arm else next(dmp["joints"] for u, dmp in damped if u == uid)
            p.setJointMotorControlArray(uid, js, p.TORQUE_CONTROL, forces=list(f))
        p.stepSimulation()
print(json.dumps([s[0] for s in p.getJointStates(arm, joints)]))
"""


@pytest.mark.parametrize(("spec_file", "world", "arm"), [(REACH_COLORS, "arm4/black", "arm4"),
                                                          ("specs/modular/visual_manipulation.compo", "arm3/push", "arm3")])
def test_the_exported_manifest_rebuilds_the_same_motion(spec_file: str, world: str, arm: str, tmp_path: Path) -> None:
    """PyBullet alone, following the manifest (load, `after_load`, `callsPerControlStep`, and
    `implicitDamping` before every call), moves the arm as the backend does: the same joint
    angles, to rounding (the damping's solve is numpy's here), after 20 control steps of a
    constant torque. Without `after_load` Bullet's velocity motors hold the arm (reach_colors'
    first joint at 0.025 rad against the backend's -0.074); with the motors off but Bullet's
    other defaults it is 2.5e-4 rad off (session 21)."""
    out = cli("export", spec_file, "--backend", "pybullet", "--world", world, "-o", str(tmp_path))
    assert out.returncode == 0, out.stderr
    r = subprocess.run([sys.executable, "-c", REBUILD, str(tmp_path / f"{world.replace('/', '_')}__scene.json"), arm],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    scene = lower(load(spec_file), world)
    sim = backends.get_backend("pybullet").build(scene)
    sim.reset(scene.default_state())
    for _ in range(20):
        sim.step(np.full(sim.n_ctrl, 0.5))
    import json

    rebuilt = np.array(json.loads(r.stdout.strip().splitlines()[-1]))
    assert np.abs(rebuilt).max() > 0.05  # the arm moved
    np.testing.assert_allclose(rebuilt, sim.qpos(), rtol=0, atol=1e-12)


def test_the_exported_manifest_rebuilds_a_position_servo(tmp_path: Path) -> None:
    """A robot with position servos (`control = "position"`): the manifest gives their PD force law
    (`positionServo`), and PyBullet alone, following it, moves the arm as the backend does."""
    from test_parity import SERVO_SPEC

    spec_file = tmp_path / "servo.compo"
    spec_file.write_text(SERVO_SPEC)
    out = cli("export", str(spec_file), "--backend", "pybullet", "--world", "servo_arm/goal", "-o", str(tmp_path))
    assert out.returncode == 0, out.stderr
    import json

    manifest_file = tmp_path / "servo_arm_goal__scene.json"
    arm = next(b for b in json.loads(manifest_file.read_text())["bodies"] if b["element"] == "servo_arm")
    assert arm["positionServo"]["kp"] == [50.0, 50.0] and arm["positionServo"]["forceRange"] == [[-5.0, 5.0]] * 2
    r = subprocess.run([sys.executable, "-c", REBUILD, str(manifest_file), "servo_arm"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    scene = lower(load(str(spec_file)), "servo_arm/goal")
    sim = backends.get_backend("pybullet").build(scene)
    sim.reset(scene.default_state())
    for _ in range(20):
        sim.step(np.full(sim.n_ctrl, 0.5))
    rebuilt = np.array(json.loads(r.stdout.strip().splitlines()[-1]))
    assert np.abs(rebuilt - 0.5).max() < 0.1  # the servos drove the arm to near its target angles
    np.testing.assert_allclose(rebuilt, sim.qpos(), rtol=0, atol=1e-12)


def test_exported_manifest_gives_a_damped_arm_its_damping(tmp_path: Path) -> None:
    """reach_colors' damped 4-link arm: one call per physics step of 0.01 s, 5 per control step,
    Bullet's own joint damping off and the joints' damping listed for the backend's implicit
    scheme (`PybulletSim._implicit_damping`)."""
    out = cli("export", REACH_COLORS, "--backend", "pybullet", "--world", "arm4/black", "-o", str(tmp_path))
    assert out.returncode == 0, out.stderr
    import json

    manifest = json.loads((tmp_path / "arm4_black__scene.json").read_text())
    assert manifest["callsPerControlStep"] == 5 and manifest["numSubSteps"] == 0
    assert manifest["fixedTimeStep"] == pytest.approx(0.01)
    arm = next(b for b in manifest["bodies"] if b["element"] == "arm4")
    assert arm["implicitDamping"] == {"joints": [0, 1, 2, 3], "damping": [1.0] * 4}
    assert arm["after_load"]["jointDampingOff"] == [0, 1, 2, 3]
    assert all("implicitDamping" not in b for b in manifest["bodies"] if b["element"] != "arm4")


@pytest.mark.parametrize("shape", ["capsule", "cylinder"])
def test_round_visual_meshes_have_outward_unit_normals(shape: str) -> None:
    """The OBJ drawn for a capsule or cylinder: as many faces as its rings make, every normal of
    unit length and none pointing towards the axis segment, a capsule's vertices on its surface."""
    from compodsl_pybullet.meshes import RINGS, SEGMENTS, visual_mesh

    from compodsl.scene import Geom

    radius, half = 0.04, 0.2
    mesh = visual_mesh(Geom("g", shape, (radius, half)))
    assert mesh is not None and mesh[0].endswith(".obj")
    lines = [ln.split() for ln in mesh[1].splitlines()]
    v = np.array([[float(x) for x in ln[1:]] for ln in lines if ln[0] == "v"])
    n = np.array([[float(x) for x in ln[1:]] for ln in lines if ln[0] == "vn"])
    faces = [ln[1:] for ln in lines if ln[0] == "f"]
    bands = 2 * RINGS + 1 if shape == "capsule" else 3  # rings of quads: hemispheres and side; or caps and side
    assert len(v) == len(n) and len(faces) == 2 * SEGMENTS * bands
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
    axis_point = np.stack([np.zeros(len(v)), np.zeros(len(v)), np.clip(v[:, 2], -half, half)], axis=1)
    out = v - axis_point
    if shape == "capsule":
        assert np.allclose(np.linalg.norm(out, axis=1), radius, atol=1e-6)
    assert (np.einsum("ij,ij->i", out, n) >= -1e-9).all()
    assert all(int(i.split("//")[0]) <= len(v) for f in faces for i in f)


def test_golden_mjcf(reach_colors: compodsl.ir.Spec, tmp_path: Path) -> None:
    """The MJCF of one world is pinned: a change to the lowering shows up here.
    Regenerate with COMPODSL_UPDATE_GOLDEN=1 after checking the diff."""
    [path] = backends.get_backend("mujoco").export(lower(reach_colors, "arm3/red"), tmp_path)
    text = path.read_text()
    if os.environ.get("COMPODSL_UPDATE_GOLDEN"):
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(text)
    assert text == GOLDEN.read_text()


BLOCKS = {"red_block": (1, 0, 0), "green_block": (0, 0.5, 0), "yellow_block": (1, 1, 0), "black_block": (0, 0, 0)}


def chroma(rgb: np.ndarray) -> np.ndarray:
    """Colour with the lighting's brightness divided out (dark stays black)."""
    m = float(rgb.max())
    return rgb / m if m > 0.15 else np.zeros(3)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", [0, 5])
def test_each_block_colour_is_found_at_its_projected_position(backend: str, seed: int) -> None:
    env = env_for(REACH_COLORS, "arm4/yellow", backend)
    env.reset(seed=seed)
    cam = env.scene.cameras[0]
    seg = env.sim.segmentation(cam)
    rgb = env.sim.render(cam).astype(float) / 255
    names = [e.name for e in env.scene.elements]
    for name in BLOCKS:
        idx = names.index(name) + 1
        pos = env.sim.element_position(name)
        col, row = cam.project((pos[0], pos[1], 0.1))  # the block's top face
        r, c = int(row), int(col)
        assert seg[r, c] == idx, f"{name} not at its projected pixel {(r, c)}"
        mean = chroma(rgb[seg == idx].mean(axis=0))
        nearest = min(BLOCKS, key=lambda n: float(np.linalg.norm(mean - chroma(np.array(BLOCKS[n])))))
        assert nearest == name, f"{name}: mean colour {mean} is closest to {nearest}"


IMAGE_TASKS = [(REACH_COLORS, f"arm3/{c}") for c in ("red", "green", "yellow", "black")] + [
    ("specs/modular/visual_manipulation.compo", f"arm3/{t}") for t in ("reach", "push", "peg")]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(("spec_file", "world"), IMAGE_TASKS, ids=[w for _, w in IMAGE_TASKS])
def test_every_task_object_stands_out_from_the_floor(spec_file: str, world: str, backend: str) -> None:
    """An image policy can only learn what it can see: each task object (the
    reach target, the pushed block and its goal, the hole's marker) differs from
    the floor around it by at least 40 grey levels, in both renderers. A white
    target on the default near-white floor differed by 14-24 and its task module
    never learnt to find it (docs/results/chapter3.md, Table 3.2, session 10)."""
    env = env_for(spec_file, world, backend)
    cam = env.scene.cameras[0]
    names = [e.name for e in env.scene.elements]
    floor = 1 + next(i for i, e in enumerate(env.scene.elements) if e.kind == "floor")
    assert env.scene.task is not None
    objects = [n for n in env.scene.task.elements.values()
               if next(e for e in env.scene.elements if e.name == n).mount is None]  # not the peg on the tip
    assert objects
    seen: dict[str, list[float]] = {n: [] for n in objects}
    for seed in range(4):
        env.reset(seed=seed)
        rgb, seg = env.sim.render(cam), env.sim.segmentation(cam)
        for n in objects:
            seen[n].append(contrast(rgb, seg, names.index(n) + 1, floor))
    low = {n: round(float(np.mean(v)), 1) for n, v in seen.items() if np.mean(v) < 40}
    assert not low, f"{world} on {backend}: task objects hardly differ from the floor: {low}"


PARITY_WORLDS = [(REACH_COLORS, "arm4/black"), ("specs/modular/visual_manipulation.compo", "arm3/push"),
                 ("specs/modular/visual_manipulation.compo", "arm3/peg")]


@pytest.mark.parametrize(("spec_file", "world"), PARITY_WORLDS, ids=[w for _, w in PARITY_WORLDS])
def test_both_renderers_draw_each_element_alike(spec_file: str, world: str) -> None:
    """One spec, one seed: every element's mean colour in MuJoCo's image is within 8
    grey levels (per channel) of pybullet's. Under MuJoCo's default headlight the
    reach_colors floor drew at 140 against 215, the white arm at 108 against 197 and
    the black block at 30 against 0, and up to 95 levels apart (session 17); under
    TinyRenderer's default light, a little off the camera's axis, visual_manipulation's
    white block drew at 247 against 210 (session 22; docs/backends.md)."""
    means = {}
    for backend in BACKENDS:
        env = env_for(spec_file, world, backend)
        env.reset(seed=1)
        cam = env.scene.cameras[0]
        rgb, seg = env.sim.render(cam).astype(float), env.sim.segmentation(cam)
        means[backend] = {e.name: rgb[seg == i + 1].mean(axis=0) for i, e in enumerate(env.scene.elements)
                          if (seg == i + 1).sum() >= 4}
    mj, pb = (means[b] for b in BACKENDS)
    assert set(mj) == set(pb) and len(mj) >= 3
    apart = {n: float(np.abs(mj[n] - pb[n]).max()) for n in mj}
    assert max(apart.values()) <= 8, f"{world}: grey levels apart per element: {apart}"


def test_both_renderers_put_each_block_on_the_same_pixels() -> None:
    """Each block's pixels (by segmentation) have the same centroid in both images, to 0.1
    pixel. TinyRenderer's unshifted projection put them 0.49 px right and 0.49 px above
    MuJoCo's (docs/backends.md, session 21)."""
    centroids = {}
    for backend in BACKENDS:
        env = env_for(REACH_COLORS, "arm4/black", backend)
        cam, found = env.scene.cameras[0], []
        for seed in range(4):
            env.reset(seed=seed)
            seg = env.sim.segmentation(cam)
            for i, e in enumerate(env.scene.elements):
                if e.kind == "block":
                    rows, cols = np.nonzero(seg == i + 1)
                    found.append((cols.mean(), rows.mean()))
        centroids[backend] = np.array(found)
    mj, pb = (centroids[b] for b in BACKENDS)
    assert len(mj) == 16
    assert np.abs(mj - pb).max() <= 0.1, f"block centroids apart (px): {np.abs(mj - pb).max(axis=0)}"


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_white_arm_is_drawn_one_shade_along_its_links(backend: str) -> None:
    """The white arm's darkest pixel is within 20 grey levels of the floor. TinyRenderer's own
    capsules faded to the ambient term along each link (153 against the floor's 215), a dark
    dashed line that pybullet-trained task modules read twice as much as MuJoCo-trained ones
    read MuJoCo's faint arm (docs/results/chapter3.md, session 21)."""
    env = env_for(REACH_COLORS, "arm4/black", backend)
    env.reset(seed=0)
    cam = env.scene.cameras[0]
    grey, seg = env.sim.render(cam).astype(float).mean(axis=-1), env.sim.segmentation(cam)
    names = [e.name for e in env.scene.elements]
    assert env.scene.robot is not None
    arm, floor = grey[seg == names.index(env.scene.robot.name) + 1], grey[seg == names.index("ground") + 1]
    assert arm.size >= 20
    assert floor.mean() - arm.min() <= 20, f"arm down to {arm.min()} against the floor's {floor.mean():.0f}"


def test_render_cli_writes_a_grid(tmp_path: Path) -> None:
    out = tmp_path / "grid.png"
    r = cli("render", REACH_COLORS, "--world", "arm3/red", "--world", "arm4/black", "--backend", "pybullet",
            "-o", str(out))
    assert r.returncode == 0, r.stderr
    from PIL import Image

    img = np.asarray(Image.open(out))
    assert img.shape[1] > img.shape[0] and img.std() > 10
    bad = cli("render", REACH_COLORS, "--world", "arm9/red", "-o", str(tmp_path / "x.png"))
    assert bad.returncode == 1 and "E113" in bad.stderr and "Traceback" not in bad.stderr


def test_check_scene_reports_every_unsupported_observation(reach_colors: compodsl.ir.Spec) -> None:
    scene = lower(reach_colors, "arm3/red")
    b = backends.get_backend("mujoco")
    assert backends.check_scene(scene, b) == []
    limited = type("Limited", (), {"name": "limited", "capabilities": backends.Capabilities(
        elements={"planar_arm": None, "floor": None, "block": None, "camera": None},
        observations=frozenset({"joint_positions"}))})()
    diags = backends.check_scene(scene, limited)  # type: ignore[arg-type]
    assert {d.code for d in diags} == {"E421"} and len(diags) == 4
    assert all(d.span is not None for d in diags)





def test_check_worlds_reports_an_unsupported_element_once(tmp_path: Path) -> None:
    f = tmp_path / "kuka.compo"
    f.write_text(SPEC_WITH_KUKA.replace("dov task { t = reach(target = ground) }",
                                        "dov task { t = reach(target = ground) u = reach(target = ground) }"))
    spec = compodsl.load(f)
    diags = backends.check_worlds(spec, "mujoco")
    assert [d.code for d in diags] == ["E420"] and diags[0].span.line == 4  # type: ignore[union-attr]
    assert backends.check_worlds(load(REACH_COLORS), "pybullet") == []


def test_mujoco_models_use_fast_render_settings() -> None:
    m = env_for(REACH_COLORS, "arm3/red", "mujoco").sim.model
    assert m.vis.quality.shadowsize == 0 and m.vis.quality.offsamples == 0
    assert (m.vis.global_.offwidth, m.vis.global_.offheight) == (640, 480)
    assert m.opt.timestep == 0.01 and tuple(m.opt.gravity) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("world", ["arm3/block", "arm4/horizontal"])
def test_pybullet_links_carry_the_scenes_friction(world: str) -> None:
    """Every link of every body gets its geoms' friction, robot links included: PyBullet's
    `changeDynamics` drops `lateralFriction` on links other than the base when damping is
    given in the same call, which had left every arm link at Bullet's default of 0.5."""
    import pybullet as p

    env = env_for("specs/modular/manipulation.compo", world, "pybullet")
    sim = env.sim
    friction = {b.name: b.geoms[0].friction for el in env.scene.elements if el.body is not None
                for b in el.body.walk() if any(g.collision != "none" for g in b.geoms)}
    assert len(friction) >= 5  # the floor, the block or drawer, three or four arm links
    for name, want in friction.items():
        uid, link = sim.links[name]
        assert p.getDynamicsInfo(uid, link, physicsClientId=sim.client)[1] == pytest.approx(want), name


def test_program_make_env_delegates_here(reach_colors: compodsl.ir.Spec) -> None:
    program = compodsl.compile(reach_colors) if hasattr(compodsl, "compile") else None
    if program is None:
        pytest.skip("compodsl.compile is not available")
    env = program.make_env("arm4/black", "pybullet")
    assert env.scene.world == "arm4/black" and env.backend == "pybullet"


INSTANCE_SPEC = """compodsl 1

import "arms.compo" as arms
import "colors.compo" as colors
element ground = floor(size = [4, 4])
element a = block(size = 0.2, color = colors.red, place = [0.5, 0.5, 0])
element b = block(size = 0.2, color = colors.blue, place = [-0.6, -0.3, 0])
camera top = camera(width = 80, height = 64, position = [0, 0, 3.5], look_at = [0, 0, 0])
scene s {{ ground a b top gravity = 0 timestep = 0.01 }}
observation seen {{ extrinsic boxes = instance_boxes(top, max = 4) extrinsic seg = segmentation(top) }}
dov robot {{ arms.arm3 }}
dov task {{ a = reach(target = a) }}
universe u = robot * task {{ scene = s observe = [seen] }}
"""


@pytest.mark.parametrize("backend", BACKENDS)
def test_instance_boxes_and_segmentation_observations(backend: str, tmp_path: Path) -> None:
    f = tmp_path / "boxes.compo"
    f.write_text(INSTANCE_SPEC.format())
    env = make_env(compodsl.load(f, lib=[ROOT / "specs" / "lib"]), "arm3/a", backend)
    obs, _ = env.reset(seed=0)
    boxes = obs["boxes"]
    assert boxes.shape == (4, 4) and (boxes[2:] == 0).all()  # two objects (not the floor, not the arm), padded
    cam = env.scene.cameras[0]
    for box, name in zip(boxes[:2], ["a", "b"], strict=True):
        col, row = cam.project(tuple(env.sim.element_position(name)))
        assert box[0] <= col / cam.width <= box[2] and box[1] <= row / cam.height <= box[3]
        assert 0.05 < box[2] - box[0] < 0.2
    names = [e.name for e in env.scene.elements]
    assert set(np.unique(obs["seg"])) >= {names.index("a") + 1, names.index("b") + 1, names.index("ground") + 1}


def _dt_spec(tmp_path: Path, scene_settings: str, universe_settings: str = "") -> compodsl.ir.Spec:
    f = tmp_path / "dt.compo"
    f.write_text(SPEC_WITH_KUKA.replace("robot kuka = kuka_iiwa()\n", "").replace("ground kuka", "ground")
                 .replace("gravity = 0 timestep = 0.01", f"gravity = 0 {scene_settings}")
                 .replace("observe = state }", f"observe = state {universe_settings} }}"))
    return compodsl.load(f)


@pytest.mark.parametrize("scene_settings,universe_settings,code", [
    ("timestep = 0.03", "", "E408"),
    ("timestep = 0.01 substeps = 2", "control_dt = 0.05", "E409"),
])
def test_control_step_must_be_whole_physics_steps(scene_settings: str, universe_settings: str, code: str,
                                                   tmp_path: Path) -> None:
    with pytest.raises(compodsl.CompoError) as e:
        lower(_dt_spec(tmp_path, scene_settings, universe_settings), "t")
    assert e.value.first.code == code and e.value.first.span is not None and e.value.first.hint


def test_scene_substeps_alone_set_the_control_step(tmp_path: Path) -> None:
    s = lower(_dt_spec(tmp_path, "timestep = 0.004 substeps = 5"), "t").settings
    assert s.substeps == 5 and s.control_dt == pytest.approx(0.02)


@pytest.mark.parametrize("backend", BACKENDS)
def test_check_env_with_its_render_check(backend: str) -> None:
    import warnings

    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env_for(REACH_COLORS, "arm3s/black", backend), skip_render_check=False)


def test_the_batched_damping_equals_the_single_bodys() -> None:
    """`DampingBatch` (many worlds' damped bodies, one numpy solve per width, for
    `PybulletBatch`) gives each body the torque `PybulletSim._implicit_damping` gives it
    alone: damped robots of 3 and 4 joints, and a damped drawer beside an undamped arm,
    each at random joint states and torques."""
    from compodsl_pybullet.damping import DampingBatch, p

    manip = "specs/modular/manipulation.compo"
    sims = [env_for(spec, w, "pybullet").sim for spec, w in [
        ("specs/modular/reach_positions.compo", "arm3/red"), ("specs/modular/reach_positions.compo", "arm4/green"),
        (manip, "arm3/horizontal"), ("specs/modular/reach_positions.compo", "arm3/black")]]
    assert all(s.damped for s in sims) and not sims[2]._robot_damped  # the drawer's damping, not the arm's
    rng = np.random.default_rng(0)
    ctrl = rng.uniform(-2, 2, (len(sims), 4))
    for s in sims:
        for b in s.damped:
            for j in b.joints:
                p.resetJointState(b.uid, j, rng.uniform(-1, 1), rng.uniform(-2, 2), physicsClientId=s.client)
    batch = DampingBatch([(s.client, s.damped) for s in sims], sims[0].scene.settings.timestep)
    batch.control(ctrl)
    got = {(c, b.uid): t for c, b, t in batch.torques()}
    assert len(got) == sum(len(s.damped) for s in sims)
    for row, s in zip(ctrl, sims):
        for b in s.damped:
            applied = [0.0] * len(b.joints)
            for i, t in zip(b.actuated or (), row):
                applied[i] = float(t)
            want = [a + t for a, t in zip(applied, s._implicit_damping(b, applied))]
            np.testing.assert_allclose(got[(s.client, b.uid)], want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
def test_the_damping_solve_equals_numpy_on_mass_matrices_plus_a_diagonal(n: int) -> None:
    """`_implicit_damping` solves (M + h D) a = f on Python floats, the binding's own
    values (numpy's solve alone costs about as much for a handful of joints): it must
    agree with numpy."""
    from compodsl_pybullet import _solve

    rng = np.random.default_rng(n)
    for _ in range(20):
        x = rng.normal(size=(n, n))
        a = x @ x.T + 0.05 * np.diag(rng.uniform(0, 1, n)) + 1e-3 * np.eye(n)
        b = rng.normal(size=n)
        np.testing.assert_allclose(_solve(b.tolist(), a.tolist()), np.linalg.solve(a, b), rtol=1e-9, atol=1e-9)
