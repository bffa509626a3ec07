"""How well a finished `compodsl run` fits each world's expert: the final checkpoint's actions
against the expert's on states the expert itself visits (it drives; the policy only predicts),
as the squared error per step, beside the random network's and the labels' second moment.
"unexplained" = policy error / second moment: 1 is a policy that learnt nothing about the
world, 0 a perfect fit. The episodes are reset seeds 777... (outside training and test seeds).

    MUJOCO_GL=egl python docs/results/chapter3/probes/fit_worlds.py SPEC RUN_DIR [EPISODES]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from common import finished_run

from compodsl import registry
from compodsl.runtime.collect import env_of, policy_of, stack_obs
from compodsl.runtime.experts import build_expert


def main(spec: str, run: Path, episodes: int) -> None:
    torch.set_num_threads(1)
    r = finished_run(spec, run)
    identity, program, plan, setup, final = r.identity, r.program, r.plan, r.setup, str(r.final)
    random_bank = program.new_bank(identity["seed"] + 1)  # the run's random baseline
    held_out = {w.name for w in program.holdout_worlds()}
    for world in program.train_worlds() + program.holdout_worlds():
        policy = policy_of(setup, world.name, final)
        random = program.policy(world, random_bank)
        random.eval()
        kind, raw = plan.expert_for(program, world).as_job()
        schema = registry.get(kind)
        assert schema is not None
        err, err_random, second = [], [], []
        for episode in range(episodes):
            env = env_of(setup, world.name)
            obs, _ = env.reset(seed=777 + episode)
            expert = build_expert(kind, schema.schema.model_validate(raw), env.scene, env.sim)
            expert.reset()
            seen, labels = [], []
            for _ in range(env.scene.settings.horizon):
                action = np.asarray(expert.act(), dtype=np.float32)
                seen.append(obs)
                labels.append(action)
                obs, *_ = env.step(action)
            a = np.stack(labels)
            with torch.no_grad():
                batch = stack_obs(seen)
                err.append(((policy(batch).numpy() - a) ** 2).sum(1).mean())
                err_random.append(((random(batch).numpy() - a) ** 2).sum(1).mean())
            second.append((a ** 2).sum(1).mean())
        split = "held out" if world.name in held_out else "train"
        print(f"{world.name:12s} {split:8s}  policy {np.mean(err):6.3f}  random {np.mean(err_random):6.3f}  "
              f"labels {np.mean(second):6.3f}  unexplained {np.mean(err) / np.mean(second):.2f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else 4)
