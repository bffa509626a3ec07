"""Table 3.2 under guided policy search's conditions: `visual_manipulation.compo` with `conditions = N`.

The thesis trains with guided policy search (§3.4.1), whose local controllers start "from
individual initial states of each system"; the authors' GPS fork (abhishekunique/gps,
`python/gps/generalized_agents/reacher_by_color_and_type.py`) tests on conditions that index
the training conditions' layouts modulo their count. The shipped spec draws a fresh layout
every episode instead. This probe derives the spec with `conditions = N` in its universe
(and, with `--updates U`, the full budget's optimiser steps set to U; `--set OLD=>NEW` edits
its text further, as in `push_state.py`), runs it at the full
budget into OUT/run, prints the held-out world's row, and then, per DAgger round, the
composed policy of that round's checkpoint on every push world's N test positions.

    MUJOCO_GL=egl python docs/results/chapter3/probes/conditions.py OUT --conditions 4 --seed 0 [--updates 40500] [--set OLD=>NEW ...]
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

from common import ROOT, apply_edits, finished_run, scratch_spec, text_edits

from compodsl.runtime.evaluate import EvalJob, evaluate_world


def derive(conditions: int, updates: int | None, edits: list[tuple[str, str]] | None = None) -> str:
    text = (ROOT / "specs" / "modular" / "visual_manipulation.compo").read_text()
    text, n = re.subn(r"^  holdout arm4/push$", f"  conditions = {conditions}\n  holdout arm4/push", text, flags=re.M)
    if n != 1:
        raise SystemExit("visual_manipulation.compo no longer holds out `arm4/push` on its own line: update this probe")
    if updates is not None:
        text, n = re.subn(r"(budget full \{[^}]*updates = )\d+", rf"\g<1>{updates}", text)
        if n != 1:
            raise SystemExit("the full budget no longer sets `updates`: update this probe")
    return apply_edits(text, edits or [])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="folder for the scratch project and the run")
    ap.add_argument("--conditions", type=int, default=4)
    ap.add_argument("--updates", type=int, default=None, help="the full budget's optimiser steps (default: the spec's)")
    ap.add_argument("--set", action="append", default=[], help="OLD=>NEW text edit of the derived spec")
    ap.add_argument("--seed", default="0")
    ap.add_argument("--threads", default="1")
    args = ap.parse_args()
    spec = scratch_spec(args.out, "visual_manipulation", derive(args.conditions, args.updates, text_edits(args.set)), "conditions.py")
    run = args.out / "run"
    subprocess.run([sys.executable, "-m", "compodsl", "run", str(spec), "--budget", "full", "--workers", "1",
                    "--threads", args.threads, "--seed", args.seed, "--out", str(run)], check=True,
                   stdout=subprocess.DEVNULL)
    report = json.loads((run / "report.json").read_text())
    print(json.dumps({r["method"]: r["value"] for r in report["results"] if r["split"] == "holdout"}))
    done = finished_run(str(spec), run)
    program, plan = done.program, done.plan
    for r in range(plan.rounds):
        for w in (w.name for w in program.worlds if w.value("task") == "push"):
            expert = plan.expert_for(program, program.world(w)).as_job()
            job = EvalJob(done.setup, w, str(run / "train" / f"round{r}" / "final"), int(args.seed) + 1,
                          (("composed", "composed", None, None),), (0,), args.conditions, 1, plan.metric_last,
                          expert, plan.metric)
            v = evaluate_world(job)["values"]["composed"]
            print(json.dumps({"round": r, "world": w, "composed": [round(x, 3) for x in v],
                              "mean": round(sum(v) / len(v), 3)}))


if __name__ == "__main__":
    main()
