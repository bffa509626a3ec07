"""Table 3.2 without images: `visual_manipulation` with the push and peg tasks on coordinates.

Is push unlearnt because the images hide something? This probe derives a spec from
`specs/modular/visual_manipulation.compo` whose task module reads the goal's and the moved
object's coordinates (`manipulation`'s `goal_object_task`) instead of the camera, drops the
reach task (it moves no object for `object_position()`), writes it into a scratch project
with a copy of `specs/lib`, runs it at the full budget and prints `fit_worlds.py` on it.
`--set OLD=>NEW` edits the derived spec's text (repeatable), e.g.
`--set "demos = 120=>demos = 1000"`. A run takes 40 s to 10 minutes (state observations).

    MUJOCO_GL=egl python docs/results/chapter3/probes/push_state.py OUT [--set OLD=>NEW ...]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from common import ROOT, apply_edits, scratch_spec, text_edits

EDITS = [
    ("observation pixels {\n  extrinsic image = image(top)\n}",
     "observation coordinates {\n  extrinsic target = target_position()\n  extrinsic object = object_position()\n}"),
    ("observe = [arms.arm_state, pixels]", "observe = [arms.arm_state, coordinates]"),
    ("module task[task](obs.image, obs.ee) -> z = nets.conv_task",
     "module task[task](obs.target, obs.object, obs.ee) -> z = nets.goal_object_task"),
    ('  precision = "auto"\n', ""),
    ("  reach = reach(white_target, scene = reach_scene)\n", ""),
    ("    reach_osc(gain = 8.0),\n", ""),
    ("wrong(task.reach)", "wrong(task.peg)"),
]


def derive(extra: list[tuple[str, str]]) -> str:
    return apply_edits((ROOT / "specs" / "modular" / "visual_manipulation.compo").read_text(), EDITS + extra)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="folder for the scratch project and the run")
    ap.add_argument("--set", action="append", default=[], help="OLD=>NEW text edit of the derived spec")
    ap.add_argument("--seed", default="0")
    args = ap.parse_args()
    spec = scratch_spec(args.out, "push_state", derive(text_edits(args.set)), "push_state.py")
    run = args.out / "run"
    subprocess.run([sys.executable, "-m", "compodsl", "run", str(spec), "--budget", "full", "--workers", "2",
                    "--threads", "2", "--seed", args.seed, "--out", str(run)], check=True)
    subprocess.run([sys.executable, str(Path(__file__).with_name("fit_worlds.py")), str(spec), str(run), "3"],
                   check=True)


if __name__ == "__main__":
    main()
