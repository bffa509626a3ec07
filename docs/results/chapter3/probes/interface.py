"""Table 3.2's held-out pairing: does the push task module hand arm4's robot module inputs it never met?

arm4's robot module trains on the outputs z of the reach and peg task modules only; the held-out
`arm4/push` feeds it the push module's z. This probe takes a finished `probes/conditions.py` run,
rolls the composed held-out policy out from the N conditions, and measures how far each step's
z = task[push](image, ee) lies from the z's arm4's head was trained on (task[reach] and task[peg] on
the arm4 worlds' data, every round): the distance to the nearest of them, over the same distance for
z's of those training worlds themselves held out of the set (1 = as close as training inputs are to
each other). The same for the composed policy of a training world, `arm3/push`, against the z's
arm3's head was trained on (reach, peg and push), for comparison. A run that holds out another
world (`--set "  holdout arm4/push=>  holdout arm4/reach"`) is measured the same way for its pairing.

    MUJOCO_GL=egl python docs/results/chapter3/probes/interface.py OUT   # OUT of probes/conditions.py
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from common import FinishedRun, finished_run, world_rig

from compodsl import checkpoint as ckpt
from compodsl.runtime.collect import obs_tensors
from compodsl.runtime.evaluate import Actor, rollout

ROWS = 3000  # rows drawn from each world's data per round


def task_z(bank, task: str, image: np.ndarray, ee: np.ndarray) -> torch.Tensor:
    """task[task]'s output on uint8 images and end-effector positions, in chunks (eval mode)."""
    module = bank.member("task", task)
    out = []
    with torch.no_grad():
        for i in range(0, len(image), 500):
            t = obs_tensors({"image": image[i:i + 500], "ee": ee[i:i + 500]}, batch=False)
            out.append(module([t["image"], t["ee"]]))
    return torch.cat(out)


def training_z(bank, data: Path, rounds: int, worlds: list[tuple[str, str]], rng: np.random.Generator) -> torch.Tensor:
    """z's of (world file stem, task) pairs over every round's data, ROWS drawn per file."""
    zs = []
    for r in range(rounds):
        for stem, task in worlds:
            d = np.load(data / f"round{r}" / f"{stem}.npz")
            rows = np.sort(rng.choice(len(d["obs.ee"]), size=min(ROWS, len(d["obs.ee"])), replace=False))
            zs.append(task_z(bank, task, d["obs.image"][rows], d["obs.ee"][rows]))
    return torch.cat(zs)


def nearest(query: torch.Tensor, pool: torch.Tensor) -> torch.Tensor:
    return torch.cat([torch.cdist(q, pool).min(dim=1).values for q in query.split(1000)])


def ratio(query: torch.Tensor, pool: torch.Tensor, rng: np.random.Generator) -> dict[str, float]:
    """query's nearest-neighbour distances to pool, over those of 1,000 pool rows held out of it."""
    held = torch.from_numpy(rng.choice(len(pool), size=1000, replace=False))
    keep = torch.ones(len(pool), dtype=torch.bool)
    keep[held] = False
    scale = float(nearest(pool[held], pool[keep]).median())
    d = nearest(query, pool[keep]) / scale
    return {"median": round(float(d.median()), 2), "p90": round(float(d.quantile(0.9)), 2),
            "within_scale": round(scale, 4)}


class Recording:
    """An actor for `evaluate.rollout` that keeps every observation it is asked to act on."""

    def __init__(self, act: Actor) -> None:
        self.act, self.seen = act, []

    def reset(self) -> None:
        self.act.reset()

    def __call__(self, obs: list[dict[str, np.ndarray]], live: list[int]) -> list[np.ndarray]:
        self.seen += [obs[i] for i in live]
        return self.act(obs, live)


def composed_states(done: FinishedRun, world: str) -> tuple[np.ndarray, np.ndarray]:
    """Images and end-effector positions of the composed policy's episodes from each condition,
    rolled out as the evaluation does."""
    env, _, policy = world_rig(done, world)
    rec = Recording(Actor(policy=policy))
    for c in range(env.scene.settings.conditions):
        rollout([env], rec, [c], conditions=[c])
    return np.stack([o["image"] for o in rec.seen]), np.stack([o["ee"] for o in rec.seen])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="the OUT folder of a finished probes/conditions.py run")
    ap.add_argument("--seed", type=int, default=0, help="for the rows drawn")
    args = ap.parse_args()
    done = finished_run(str(args.out / "project" / "modular" / "visual_manipulation.compo"), args.out / "run")
    bank = done.program.new_bank(0)
    ckpt.load(bank, done.final)
    bank.eval()
    rng = np.random.default_rng(args.seed)
    data, rounds = args.out / "run" / "data", done.plan.rounds
    [held] = [w.name for w in done.program.holdout_worlds()]
    robot, task = held.split("/")
    trained = [w.name.split("/") for w in done.program.train_worlds()]  # (robot, task), in the universe's order
    other = next(r for r, t in trained if r != robot and t == task)  # the control: a trained pairing
    own = [(f"{robot}__{t}", t) for r, t in trained if r == robot]
    same_task = [(f"{r}__{task}", task) for r, t in trained if t == task]
    control = [(f"{other}__{t}", t) for _, t in own] + [(f"{other}__{task}", task)]
    held_z = task_z(bank, task, *composed_states(done, held))
    control_z = task_z(bank, task, *composed_states(done, f"{other}/{task}"))
    own_pool = training_z(bank, data, rounds, own, rng)
    task_pool = training_z(bank, data, rounds, same_task, rng)
    control_pool = training_z(bank, data, rounds, control, rng)
    names = ", ".join(t for _, t in own)
    others = " and ".join(f"{s.split('__')[0]}'s" for s, _ in same_task)
    print(json.dumps({f"held-out {held}: {task} z vs {robot}'s training z ({names})": ratio(held_z, own_pool, rng)}))
    print(json.dumps({f"held-out {held}: {task} z vs {others} {task} z": ratio(held_z, task_pool, rng)}))
    print(json.dumps({f"trained {other}/{task}: {task} z vs {other}'s training z ({', '.join(t for _, t in control)})":
                      ratio(control_z, control_pool, rng)}))
    norms = {name: round(float(z.norm(dim=1).median()), 3) for name, z in
             ((f"held-out {task}", held_z), (f"{robot} training", own_pool), (f"{task} training", task_pool))}
    print(json.dumps({"median |z|": norms}))


if __name__ == "__main__":
    main()
