"""Collection with MuJoCo renderers shared per world against one renderer per env.

`compodsl_mujoco` gives every sim compiled from one MjSpec the same renderer (a GL
context and its buffers): the lockstep envs of a collection job, and a world's envs
built again after the runtime's env cache closed them. Both configurations run one
worker's share of an expert collection round at the spec's full budget (every other
job of `jobs_for`, as the first of two workers gets them) through the runtime's own
`collect`, each in a fresh process (the renderers are process-wide), taking turns:

- baseline: one renderer per env, closed with it, as before session 29 (the bench's
  child puts the old `MujocoSim._renderer` and `close` back);
- candidate: the shared renderers, as the backend builds sims now.

Both collect the same data; the bench checks that by a digest of every array. Prints
one line per process and one JSON line: per spec the median over rounds of the
baseline's seconds over the candidate's in the same round (> 1: sharing is faster),
with each configuration's peak resident memory.

    MUJOCO_GL=egl python bench/collect_render.py [--rounds N] [--specs reach_colors visual_manipulation]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import sys
import time
from pathlib import Path
from typing import Any

from turns import child_env, in_turns, paired

ROOT = Path(__file__).resolve().parents[1]
SPECS = {"reach_colors": "specs/modular/reach_colors.compo",
         "visual_manipulation": "specs/modular/visual_manipulation.compo"}


def measure(spec: str, shared: bool) -> dict[str, object]:
    """One configuration in this process: seconds for the worker's share of round 0."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import compodsl_mujoco
    import numpy as np

    import compodsl
    from compodsl.runtime.collect import Setup, collect, jobs_for
    from compodsl.runtime.plan import make_plan

    if not shared:  # the backend before session 29: each sim its own renderers, closed with it
        import mujoco

        def own_renderer(sim: Any, camera: Any, segmentation: bool) -> mujoco.Renderer:
            mine = sim.__dict__.setdefault("own_renderers", {})
            key = (camera.width, camera.height, segmentation)
            if key not in mine:
                mine[key] = mujoco.Renderer(sim.model, camera.height, camera.width)
                if segmentation:
                    mine[key].enable_segmentation_rendering()
            return mine[key]

        def close_own(sim: Any) -> None:
            for r in sim.__dict__.pop("own_renderers", {}).values():
                r.close()

        compodsl_mujoco.MujocoSim._renderer = own_renderer  # type: ignore[method-assign]
        compodsl_mujoco.MujocoSim.close = close_own  # type: ignore[method-assign]
    os.chdir(ROOT)
    p = compodsl.compile(spec)
    plan = make_plan(p, "full")
    setup = Setup(spec, None, "mujoco")
    experts = {w.name: plan.expert_for(p, w).as_job() for w in p.train_worlds()}
    demos = plan.train.demos
    jobs = jobs_for(setup, list(experts), 0, demos, seed=0, noise=plan.noise, experts=experts, policy=None,
                    chunk=max(1, demos // 4))[::2]  # the chunk the runtime uses; the first of two workers' share
    digest = hashlib.sha1()
    t = time.perf_counter()
    for job in jobs:
        data = collect(job)
        digest.update(b"".join(np.ascontiguousarray(data[k]).tobytes() for k in sorted(data)))
    return {"s": time.perf_counter() - t, "jobs": len(jobs), "digest": digest.hexdigest(),
            "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=3, help="turns per configuration and spec")
    ap.add_argument("--specs", nargs="+", choices=sorted(SPECS), default=list(SPECS))
    ap.add_argument("--child", nargs=2, metavar=("SPEC", "SHARED"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(SPECS[args.child[0]], args.child[1] == "1")))
        return
    env = child_env(ROOT, ROOT / "backends", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    results = []
    for name in args.specs:
        base, cand = in_turns([sys.executable, __file__, "--child", name], args.rounds, env, name,
                              lambda row: f"{row['s']:.1f} s, {row['maxrss_mb']} MB")
        assert len({r["digest"] for r in base + cand}) == 1, f"{name}: the two configurations collected different data"
        results.append({
            "spec": SPECS[name], "jobs": base[0]["jobs"], "ratio_paired": paired(base, cand, "s"),
            **{f"{k}_s": [round(r["s"], 2) for r in rs] for k, rs in (("baseline", base), ("candidate", cand))},
            **{f"{k}_maxrss_mb": max(r["maxrss_mb"] for r in rs) for k, rs in (("baseline", base), ("candidate", cand))},
        })
    print(json.dumps({
        "bench": "collect_render", "ratio": results[0]["ratio_paired"],
        "baseline": "one MuJoCo renderer per env (before session 29)",
        "candidate": "renderers shared by the sims of one MjSpec, as compodsl_mujoco builds them",
        "timing": f"one worker's share of an expert collection round at the full budget, {args.rounds} fresh "
                  "processes per configuration taking turns; ratio_paired = median of baseline / candidate "
                  "within a turn; the collected data are checked equal",
        "load_avg": round(os.getloadavg()[0], 2), "cores": os.cpu_count(), "results": results,
    }))


if __name__ == "__main__":
    main()
