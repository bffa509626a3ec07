"""How far each task object of `visual_manipulation` stands out from the floor in the camera's
images, for other floor colours: the contrast (`compodsl.images.contrast`, grey levels over RGB)
of the reach target, the pushed block and its goal and the hole's marker, on arm3's worlds,
mean over reset seeds 0-7, on both engines. The spec is read, given another floor colour, from a
temporary copy beside it (so its imports resolve) that is removed afterwards.

    MUJOCO_GL=egl python docs/results/chapter3/probes/floor_contrast.py 0.9 0.5 0.3
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np

import compodsl
from compodsl.images import contrast

SPEC = Path(__file__).resolve().parents[4] / "specs" / "modular" / "visual_manipulation.compo"
FLOOR = "element ground = floor(size = [4, 4], color = colors.mid_grey)"
WORLDS = ("arm3/reach", "arm3/push", "arm3/peg")


def main(floors: list[str]) -> None:
    text = SPEC.read_text()
    assert FLOOR in text, "the spec's floor line changed; update the probe"
    copy = SPEC.with_name("_floor_contrast_probe.compo")
    print(f"{'floor':>5s} {'engine':9s} " + " ".join(f"{n:>13s}" for n in
          ("white_target", "white_block", "red_goal", "marked_hole", "arm")))
    try:
        for f in floors:
            copy.write_text(text.replace(FLOOR, f"element ground = floor(size = [4, 4], color = rgba({f}, {f}, {f}, 1))"))
            program = compodsl.compile(str(copy))
            for backend in ("mujoco", "pybullet"):
                seen: dict[str, list[float]] = {}
                for w in WORLDS:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        env = program.make_env(w, backend)
                    names = [e.name for e in env.scene.elements]
                    floor = names.index("ground") + 1
                    assert env.scene.task is not None and env.scene.robot is not None
                    objects = [n for n in env.scene.task.elements.values()
                               if env.scene.element(n).mount is None] + [env.scene.robot.name]
                    for seed in range(8):
                        env.reset(seed=seed)
                        cam = env.scene.cameras[0]
                        rgb, seg = env.sim.render(cam), env.sim.segmentation(cam)
                        for n in objects:
                            seen.setdefault("arm" if n == env.scene.robot.name else n, []).append(
                                contrast(rgb, seg, names.index(n) + 1, floor))
                    env.close()
                print(f"{f:>5s} {backend:9s} " + " ".join(
                    f"{np.mean(seen[n]):13.1f}" for n in ("white_target", "white_block", "red_goal", "marked_hole", "arm")))
    finally:
        copy.unlink(missing_ok=True)


if __name__ == "__main__":
    main(sys.argv[1:] or ["0.9", "0.5"])
