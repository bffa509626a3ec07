"""Env stepping against raw engine stepping, per backend, on the same compiled models.

For each backend, in one run, on the same compiled model with the same
substeps (control_dt / timestep physics steps per control step):

(a) single env: `CompoEnv.step` (clip action, step, build the Dict
    observation, decomposed cost) against a bare loop of `mj_step(m, d,
    substeps)` / `stepSimulation()` on that env's own model (for the damped
    arms, which PyBullet steps once per physics step with MuJoCo's implicit
    damping torque set before each, `PybulletSim._physics_step`, as the env
    does);
(b) 16 worlds: `MultiWorldEnv.step` (batched observations and costs) against
    a bare loop stepping the same 16 models once each (PyBullet's damped worlds
    one physics step of them all at a time, their damping torques solved
    together, `DampingBatch`, as `PybulletBatch` steps them).

Both sides run the same physics: in MuJoCo a constant torque of 0.5 N m on
every joint (the raw loop sets `d.ctrl` once; MuJoCo keeps it), in PyBullet
zero torque (a bare `stepSimulation` applies none: PyBullet clears torques
after every step), which is its cheapest physics, so there the env's
overhead weighs the most.

World: `reach_positions` (state observations: joint angles and velocities,
fingertip position and velocity, four block positions; cost = distance + 0.1
torque squared). ratio = candidate rate / raw rate (> 1: candidate faster), the median over
alternating short rounds of candidate and baseline.
Goals: (a) >= 0.6, (b) >= 0.8. For PyBullet the bench also measures the
API floor: the fewest binding calls any env needs per world and step (set
torques, step, read the joints; for a damped world, per physics step, the reads
and the solve of its implicit damping torque too) against the raw step, once for
one world and once for the 16; no env over PyBullet's Python API can beat it. Every
PyBullet call here, raw or not, passes its arguments positionally, the
fastest form (PyBullet parses keywords in about twice the time; the env's
calls are positional too).

    python bench/env_step.py [--steps N] [--repeats R]
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import compodsl  # noqa: E402
from compodsl.envs import CompoEnv, MultiWorldEnv, make_env  # noqa: E402

SPEC = Path(__file__).resolve().parent.parent / "specs" / "modular" / "reach_positions.compo"
TORQUE = {"mujoco": 0.5, "pybullet": 0.0}  # what the raw loop can hold on each engine (see above)


def raw_stepper(env: CompoEnv, backend: str):  # type: ignore[no-untyped-def]
    """The engine's own step call on this env's model, nothing else."""
    if backend == "mujoco":
        import mujoco

        m, d, n = env.sim.model, env.sim.data, env.sim.substeps  # type: ignore[attr-defined]
        d.ctrl[:] = TORQUE["mujoco"]
        return lambda: mujoco.mj_step(m, d, n)
    import pybullet as p

    sim = env.sim
    if sim.calls == 1:  # type: ignore[attr-defined]
        c = sim.client  # type: ignore[attr-defined]
        return lambda: p.stepSimulation(c)  # positional: PyBullet's fastest form of the call
    # a damped scene: a call per physics step with the damping torque set before it: the same physics
    return physics_steps(sim, [0.0] * sim.n_ctrl)  # type: ignore[attr-defined]


def physics_steps(sim, forces: list[float]):  # type: ignore[no-untyped-def]
    """One control step's fewest PyBullet calls for a world with these torques: set them and
    step (once, or per physics step with a damped scene's damping torque, `PybulletSim._physics_step`)."""
    import pybullet as p

    c, uid, acts, calls = sim.client, sim.robot_uid, sim.act_joints, range(sim.calls)
    z = [0.0] * len(acts)  # the targets and gains TORQUE_CONTROL ignores, so that every argument is positional
    if sim.calls == 1:
        def once() -> None:
            p.setJointMotorControlArray(uid, acts, p.TORQUE_CONTROL, z, z, forces, z, z, c)
            p.stepSimulation(c)
        return once
    physics_step = sim._physics_step

    def per_physics_step() -> None:
        for _ in calls:  # torques are cleared after every call
            physics_step(forces)
    return per_physics_step


def damped_physics_steps(sims, torque: float):  # type: ignore[no-untyped-def]
    """`physics_steps` for many damped worlds at once: one physics step of them all at a
    time, their damping torques solved together with `DampingBatch`, as `PybulletBatch`
    steps them (for one world, `physics_steps`' Python-float solve is the faster)."""
    import pybullet as p
    from compodsl_pybullet.damping import DampingBatch

    assert all(s.calls > 1 and s._robot_damped and not s.servo for s in sims) and len({s.calls for s in sims}) == 1
    batch = DampingBatch([(s.client, s.damped) for s in sims], sims[0].scene.settings.timestep)
    batch.control(np.full((len(sims), max(s.n_ctrl for s in sims)), torque))
    clients, calls, stepsim, apply = [s.client for s in sims], range(sims[0].calls), p.stepSimulation, batch.apply

    def together() -> None:
        for _ in calls:
            apply()
            for c in clients:
                stepsim(c)
    return together


def stepping_16(envs: list[CompoEnv], backend: str, floor: bool) -> list:  # type: ignore[type-arg]
    """The raw calls (or, with `floor`, the fewest an env needs) that step these worlds once
    each: per world, but PyBullet's damped worlds together (`damped_physics_steps`)."""
    if backend == "mujoco":
        return [raw_stepper(e, backend) for e in envs]
    sims = [e.sim for e in envs]
    one_call = [physics_steps(s, [TORQUE[backend]] * s.n_ctrl) if floor else raw_stepper(e, backend)  # type: ignore[attr-defined]
                for e, s in zip(envs, sims) if s.calls == 1]  # type: ignore[attr-defined]
    damped = [s for s in sims if s.calls > 1]  # type: ignore[attr-defined]
    return one_call + ([damped_physics_steps(damped, TORQUE[backend])] if damped else [])


def paired_rates(candidate, baseline, steps: int, rounds: int) -> tuple[float, float, float]:  # type: ignore[no-untyped-def]
    """Alternate short timed chunks of candidate and baseline so that load from
    other processes hits both alike; return (candidate rate, baseline rate,
    median of the per-round ratios), rates as the best chunk of each."""
    ratios, best_c, best_b = [], 0.0, 0.0
    chunk = max(1, steps // rounds)
    for _ in range(rounds):
        t = time.perf_counter()
        baseline(chunk)
        rb = chunk / (time.perf_counter() - t)
        t = time.perf_counter()
        candidate(chunk)
        rc = chunk / (time.perf_counter() - t)
        ratios.append(rc / rb)
        best_c, best_b = max(best_c, rc), max(best_b, rb)
    return best_c, best_b, float(np.median(ratios))


def bench_backend(spec: compodsl.ir.Spec, backend: str, steps: int, repeats: int) -> dict[str, float]:
    worlds = [w.name for w in __import__("compodsl.worlds", fromlist=["WorldSpace"]).WorldSpace(
        spec, __import__("compodsl.scene", fromlist=["find_universe"]).find_universe(spec))]
    env = make_env(spec, "arm3/red", backend)
    env.reset(seed=0)
    action = np.full(env.action_space.shape, TORQUE[backend], dtype=np.float32)

    def env_loop(n: int) -> None:
        step = env.step
        for _ in range(n):
            step(action)

    raw = raw_stepper(env, backend)

    def raw_loop(n: int) -> None:
        for _ in range(n):
            raw()

    env_loop(200)  # warm up
    single_env, single_raw, single_ratio = paired_rates(env_loop, raw_loop, steps, repeats)
    floor_ratio = float("nan")
    if backend == "pybullet":
        # The fewest PyBullet calls any env needs per step: set torques, step, read the joints.
        import pybullet as p

        sim = env.sim
        c, uid, acts, joints = sim.client, sim.robot_uid, sim.act_joints, sim.robot_joints  # type: ignore[attr-defined]
        physics = physics_steps(sim, [TORQUE[backend]] * len(acts))

        def floor_loop(n: int) -> None:
            for _ in range(n):
                physics()
                p.getJointStates(uid, joints, c)

        _, _, floor_ratio = paired_rates(floor_loop, raw_loop, steps, repeats)

    envs = [make_env(spec, worlds[i % len(worlds)], backend) for i in range(16)]
    multi = MultiWorldEnv(envs)
    multi.reset(seed=0)
    groups = len(multi.groups)
    actions = [np.full(e.action_space.shape, TORQUE[backend], dtype=np.float32) for e in envs]
    raws = stepping_16(envs, backend, floor=False)

    def multi_loop(n: int) -> None:
        step = multi.step
        for _ in range(n):
            step(actions)

    def raw16_loop(n: int) -> None:
        for _ in range(n):
            for r in raws:
                r()

    multi_loop(20)
    vec_env, vec_raw, vec_ratio = paired_rates(multi_loop, raw16_loop, max(1, steps // 16), repeats)
    vec_floor_ratio = float("nan")
    if backend == "pybullet":
        # The same fewest calls for each of the 16 worlds: what bounds any batch over PyBullet's Python API.
        import pybullet as p

        reads = [(e.sim.client, e.sim.robot_uid, e.sim.robot_joints) for e in envs]  # type: ignore[attr-defined]
        physics16 = stepping_16(envs, backend, floor=True)

        def floor16_loop(n: int) -> None:
            for _ in range(n):
                for physics in physics16:
                    physics()
                for c, uid, joints in reads:
                    p.getJointStates(uid, joints, c)

        _, _, vec_floor_ratio = paired_rates(floor16_loop, raw16_loop, max(1, steps // 16), repeats)
    multi.close()
    env.close()
    return {"single_env_steps_per_s": single_env, "single_raw_steps_per_s": single_raw,
            "single_ratio": single_ratio,
            "vec16_env_steps_per_s": 16 * vec_env, "vec16_raw_steps_per_s": 16 * vec_raw,
            "vec16_ratio": vec_ratio, "substeps": float(env.scene.settings.substeps),
            "vec16_groups": float(groups), "api_floor_ratio": floor_ratio, "vec16_api_floor_ratio": vec_floor_ratio}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40000, help="control steps per measurement (single env)")
    ap.add_argument("--repeats", type=int, default=20, help="alternating timed rounds; the median ratio is reported")
    ap.add_argument("--backends", default="mujoco,pybullet")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    spec = compodsl.load(SPEC)
    results = {}
    for b in args.backends.split(","):
        r = bench_backend(spec, b, args.steps, args.repeats)
        results[b] = r
        print(f"{b:9s} single env {r['single_env_steps_per_s']:10.0f} steps/s vs raw {r['single_raw_steps_per_s']:10.0f}"
              f"  ratio {r['single_ratio']:.2f} (goal 0.6) | 16 worlds {r['vec16_env_steps_per_s']:10.0f} vs raw "
              f"{r['vec16_raw_steps_per_s']:10.0f}  ratio {r['vec16_ratio']:.2f} (goal 0.8)"
              f"  [{int(r['substeps'])} substeps]"
              + (f" | API floor (torques + step + joint read) single {r['api_floor_ratio']:.2f}"
                 f" 16 worlds {r['vec16_api_floor_ratio']:.2f}"
                 if r["api_floor_ratio"] == r["api_floor_ratio"] else ""))
    ratio = min(min(r["single_ratio"] / 0.6, r["vec16_ratio"] / 0.8) for r in results.values())
    print(json.dumps({
        "bench": "env_step", "ratio": round(min(r["vec16_ratio"] for r in results.values()), 3),
        "baseline": "raw engine stepping (mj_step(m, d, substeps) / stepSimulation) of the same models",
        "candidate": "CompoEnv.step (single) and MultiWorldEnv.step (16 worlds) with observations and costs",
        "worst_fraction_of_goal": round(ratio, 3),
        **{f"{b}_{k}": round(v, 3) for b, r in results.items() for k, v in r.items() if v == v},
    }))


if __name__ == "__main__":
    main()
