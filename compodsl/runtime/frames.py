"""Final frames of held-out episodes (runtime stage after evaluation; Fig 3.9).

Numbers say how far the fingertip ended from its target; a frame shows where
the arm went and what it reached for instead. For each held-out world and
each method (composed, the baselines, the expert), one seeded test episode
(the same reset as evaluation's test position) is run again and its last
frame rendered through the scene's figure camera. The frames are written as
`frames/<world>/<method>_p<position>.png` and tiled, methods across and test
positions down, into `plots/final_frames.png`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from compodsl.runtime.collect import env_of, program_of
from compodsl.runtime.evaluate import EvalJob, actor, rollout, test_seed


@dataclass(frozen=True)
class FrameJob:
    eval: EvalJob  # the world's evaluation job: setup, checkpoint, methods, seeds
    positions: tuple[int, ...]  # which test positions to show


def final_frames(job: FrameJob) -> dict[str, Any]:
    """{"world", "frames": {method: [image (H, W, 3) uint8 per position]}}."""
    ev = job.eval
    program = program_of(ev.setup)
    world = program.world(ev.world)
    seed = ev.seeds[0]
    frames: dict[str, list[np.ndarray]] = {}
    envs = [env_of(ev.setup, ev.world, i) for i in range(len(job.positions))]
    for method in ev.methods:
        act = actor(ev, program, world, envs, method)
        if act is None:
            continue
        rollout(envs, act, [test_seed(seed, p, 0) for p in job.positions], conditions=list(job.positions))
        frames[method[0]] = [np.asarray(e.render(), dtype=np.uint8) for e in envs]
    return {"world": ev.world, "frames": frames}


def write_frames(out: Path, results: Sequence[dict[str, Any]], positions: Sequence[int]) -> None:
    """Each frame as a PNG under `out/frames/`, and the labelled grid `out/plots/final_frames.png`."""
    from compodsl.images import png, tile
    from compodsl.runtime import files

    tiles: list[tuple[str, np.ndarray]] = []
    for res in results:
        for method, images in res["frames"].items():
            for p, img in zip(positions, images, strict=True):
                path = out / "frames" / res["world"].replace("/", "_") / f"{_slug(method)}_p{p + 1}.png"
                files.write_bytes(path, png(img))
        for k, p in enumerate(positions):
            for method, images in res["frames"].items():
                tiles.append((f"{res['world']} {method} (position {p + 1})", images[k]))
    if tiles:
        columns = max(len(r["frames"]) for r in results)
        files.write_bytes(out / "plots" / "final_frames.png", png(tile(tiles, columns)))


def _slug(method: str) -> str:
    return method.replace(":", "_").replace("=", "-").replace("/", "_")
