"""Evaluate a finished `compodsl run` of a Chapter 3 spec on worlds its `evaluate` block does not list
(the training worlds of a run made while `visual_manipulation` evaluated only its held-out world), with
the run's own final checkpoint, backend, metric, test positions and experts: is a failed composition a
failed fit? The random network is the run's (seed = run seed + 1).

    MUJOCO_GL=egl python docs/results/chapter3/probes/eval_worlds.py SPEC RUN_DIR WORLD [WORLD ...]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from common import finished_run

from compodsl.runtime.evaluate import EvalJob, evaluate_world


def main(spec: str, run: Path, worlds: list[str]) -> None:
    r = finished_run(spec, run)
    identity, program, plan, setup, final = r.identity, r.program, r.plan, r.setup, r.final
    ev = plan.evaluate
    methods = (("composed", "composed", None, None), ("random", "random", None, None),
               ("expert", "expert", None, None))
    for w in worlds:
        job = EvalJob(setup, w, str(final), identity["seed"] + 1, methods, tuple(ev.seeds), ev.positions,
                      ev.episodes, plan.metric_last, plan.expert_for(program, program.world(w)).as_job(), plan.metric)
        values = evaluate_world(job)["values"]
        print(f"{w:12s} " + "  ".join(f"{m} {np.mean(v):.3f}" for m, v in values.items()), flush=True)


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]), sys.argv[3:])
