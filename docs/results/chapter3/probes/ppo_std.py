"""Fig 3.7 at another initial exploration noise: `manipulation.compo` with every PPO block's `std` set.

Fig 3.7's second claim (scratch without shaping makes no progress) holds on two of five seeds
at the spec's `std = 0.3` (the Gaussian head's initial standard deviation, as a fraction of half
the torque range; session 12 fixed it before any run, and the thesis does not give its own).
This probe asks how the claims depend on it; it does not change the spec. It derives the spec
with `std = STD` in each `ppo(...)`, optionally keeping only the two scratch blocks and a token
supervised stage (`compodsl run` needs one; the scratch blocks do not depend on it), runs it at
the full budget into OUT/run and prints, per PPO block, the steps until an episode's final
drawer error first falls to half its start (0.15 m) and the mean final error of the
last three updates.

    MUJOCO_GL=egl python docs/results/chapter3/probes/ppo_std.py OUT --std 0.1 --seed 1 [--scratch-only]
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

from common import ROOT, scratch_spec

SCRATCH_ONLY = [  # the blocks that start from the supervised stage, which shrinks to a token one (`compodsl
    # run` needs one; the scratch blocks' seeds do not depend on it, session 19)
    (re.compile(r"\ntrain composed_init \{.*?\n\}\n", re.S), "\n"),
    (re.compile(r"\ntrain wrong_task_init \{.*?\n\}\n", re.S), "\n"),
    (re.compile(r'runs = \["composed_init", "wrong_task_init", '), 'runs = ['),
    (re.compile(r"budget full \{ demos = 120 epochs = 400 \}"),
     "budget full { demos = 2 epochs = 5 method = supervised(dagger = 0, noise = 0.1) }"),
]


def derive(std: float, scratch_only: bool) -> str:
    text = (ROOT / "specs" / "modular" / "manipulation.compo").read_text()
    text, n = re.subn(r"method = ppo\((.*)\)$", lambda m: f"method = ppo({m.group(1)}, std = {std})", text, flags=re.M)
    if n != 4:
        raise SystemExit(f"expected 4 ppo blocks in manipulation.compo, found {n}: update this probe")
    for pattern, new in SCRATCH_ONLY if scratch_only else []:
        text, k = pattern.subn(new, text)
        if k != 1:
            raise SystemExit(f"the spec no longer matches {pattern.pattern!r}: update this probe")
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="folder for the scratch project and the run")
    ap.add_argument("--std", type=float, required=True)
    ap.add_argument("--seed", default="0")
    ap.add_argument("--scratch-only", action="store_true", help="only the two scratch blocks")
    args = ap.parse_args()
    spec = scratch_spec(args.out, "manipulation", derive(args.std, args.scratch_only), "ppo_std.py")
    run = args.out / "run"
    subprocess.run([sys.executable, "-m", "compodsl", "run", str(spec), "--budget", "full", "--workers", "1",
                    "--threads", "1", "--seed", args.seed, "--out", str(run)], check=True,
                   stdout=subprocess.DEVNULL)
    report = json.loads((run / "report.json").read_text())
    for c in report["learning_curves"]:
        tail = c["final"][-3:]
        print(json.dumps({"std": args.std, "seed": int(args.seed), "run": c["run"],
                          "steps_to_final_0.15": c["steps_to_threshold_final"],
                          "final_last3": round(sum(tail) / len(tail), 3)}))


if __name__ == "__main__":
    main()
