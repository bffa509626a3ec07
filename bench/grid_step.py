"""Vectorised crafting-world stepping against a loop of single envs, same run.

Baseline: 256 `GridEnv`s (the Gymnasium env, scalar rules, one image each),
stepped one after another. Candidate: one `VectorGrid` of 256 worlds stepped
with array ops, images rendered for the whole batch. Both start from the same
seeded worlds and take the same random actions; the script checks that they
end in the same states, then prints env-steps per second for each and one
JSON line with their ratio (> 1: the vectorised stepper is faster).

    python bench/grid_step.py [--envs 256] [--steps 200]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from compodsl_grid import GridEnv, VectorGrid, compile_world

import compodsl

SPEC = Path(__file__).resolve().parent.parent / "specs" / "lib" / "crafting.compo"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", type=int, default=256)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3, help="best of this many timed runs")
    args = ap.parse_args()
    model = compile_world(compodsl.load(SPEC))
    n, steps = args.envs, args.steps
    seeds = list(range(n))
    actions = np.random.default_rng(0).integers(0, 6, size=(steps, n))

    def run_loop() -> tuple[float, list[GridEnv]]:
        envs = [GridEnv(model, horizon=steps + 1) for _ in range(n)]
        for env, seed in zip(envs, seeds, strict=True):
            env.reset(seed=seed)
        t0 = time.perf_counter()
        for t in range(steps):
            row = actions[t]
            for b, env in enumerate(envs):
                env.step(int(row[b]))
        return time.perf_counter() - t0, envs

    def run_vector() -> tuple[float, VectorGrid]:
        vec = VectorGrid(model, n)
        vec.reset(seeds)
        t0 = time.perf_counter()
        for t in range(steps):
            vec.step(actions[t])
        return time.perf_counter() - t0, vec

    loop_s = min(run_loop()[0] for _ in range(args.repeats))
    vec_s = min(run_vector()[0] for _ in range(args.repeats))
    _, envs = run_loop()
    _, vec = run_vector()
    same = all((e.state.cells[0] == vec.state.cells[b]).all() and (e.state.agent[0] == vec.state.agent[b]).all()
               and e.state.held[0] == vec.state.held[b] for b, e in enumerate(envs))
    if not same:
        raise SystemExit("vectorised and single-env stepping disagree")
    loop_rate, vec_rate = n * steps / loop_s, n * steps / vec_s
    print(f"loop of {n} GridEnv.step:  {loop_rate:12,.0f} env-steps/s")
    print(f"VectorGrid({n}).step:      {vec_rate:12,.0f} env-steps/s  (images included in both)")
    print(json.dumps({
        "bench": "grid_step", "ratio": round(vec_rate / loop_rate, 2),
        "baseline": f"loop of {n} single GridEnv.step (scalar rules, one image each)",
        "candidate": f"VectorGrid of {n} worlds (numpy step and batched render)",
        "envs": n, "steps": steps, "baseline_steps_per_s": round(loop_rate), "candidate_steps_per_s": round(vec_rate),
        "same_final_states": same,
    }))


if __name__ == "__main__":
    main()
