"""PPO fine-tuning (runtime stage 3b): Fig 3.7's learning curves on one world.

Takes a `FinetunePlan` (one `method = ppo(...)` train block), the program,
the supervised stage's checkpoint (for `init = composed` / `wrong(...)`)
and a folder; trains the world's policy with PPO and returns its learning
curve, one row per update.

- **Policy**: the spec's modules composed for the world (`Program.policy`)
  give the Gaussian's mean, run without dropout so rollouts and updates
  see the same distribution; a learnt log standard deviation per action
  dimension, starting at `std` x half the actuator range. The critic is a
  small tanh MLP on the world's non-image observation fields (not a spec
  module: it only serves the update and is not part of the composed
  policy). `init = scratch` starts the modules from fresh weights,
  `composed` from the supervised checkpoint, `wrong(d.v)` from the same
  checkpoint with DoV d's module replaced by value v's.
- **Rollouts**: `ceil(steps_per_update / horizon)` copies of the world
  stepped in lockstep, one whole episode each per update, one batched
  policy call per step. Episodes end only by the horizon (truncation), so
  GAE bootstraps from the critic at the last state. The envs are plain
  `CompoEnv`s stepped in a loop, not a `MultiWorldEnv`: until 2a650ab
  `MultiWorldEnv.reset_world` left the previous episode's robot state in
  its batch arrays, so the first observation of every later episode was
  wrong. The figures in docs/results/chapter3.md (Part 2) were measured with
  these envs; moving to `MultiWorldEnv` is possible now and not yet measured.
- **Update**: GAE(`gamma`, `lam`), clipped surrogate (`clip`), value loss,
  optional entropy bonus, `epochs` passes over shuffled minibatches,
  advantages normalised per minibatch, gradient norm clipped at 0.5.
- **Rewards**: minus the universe's cost with the spec's `shaping(...)`
  terms counted or not (`shaping = true/false`). The learning curve is
  the same for every run whatever it optimises: the task's own error
  (`task_distance()`, e.g. the drawer's distance from its goal position)
  averaged over each episode (`cost`) and over its last 5 steps (`final`),
  with the error at the episodes' start (`start`) for scale.
- **Determinism and resume**: reset seeds, action noise and minibatch
  order derive from (run seed, block, update); after each update the
  modules, log std, critic, Adam's moments and the curve are checkpointed
  atomically, so a resumed run computes what the uninterrupted one would.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from compodsl import checkpoint as ckpt
from compodsl.runtime import files
from compodsl.runtime.collect import episode_seed, obs_tensors
from compodsl.runtime.plan import FinetunePlan

#: Steps at the end of an episode that its `final` task distance averages (Table 3.1's last 5).
FINAL_STEPS = 5
#: Hidden width of the critic.
CRITIC_WIDTH = 64


class Critic(nn.Module):
    """V(s) from the concatenated non-image observation fields."""

    def __init__(self, fields: list[str], width: int) -> None:
        super().__init__()
        self.fields = fields
        self.net = nn.Sequential(nn.Linear(width, CRITIC_WIDTH), nn.Tanh(), nn.Linear(CRITIC_WIDTH, CRITIC_WIDTH),
                                 nn.Tanh(), nn.Linear(CRITIC_WIDTH, 1))

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        x = torch.cat([obs[f].reshape(len(obs[f]), -1) for f in self.fields], dim=-1)
        return self.net(x).squeeze(-1)  # type: ignore[no-any-return]


class GaussianPolicy(nn.Module):
    """The composed policy as the mean of a diagonal Gaussian, plus the critic."""

    def __init__(self, mean: nn.Module, critic: Critic, std: np.ndarray) -> None:
        super().__init__()
        self.mean, self.critic = mean, critic
        self.log_std = nn.Parameter(torch.as_tensor(np.log(std), dtype=torch.float32))

    def dist(self, obs: dict[str, Tensor]) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.mean(obs), self.log_std.exp())


@dataclass(frozen=True)
class FinetuneJob:
    plan: FinetunePlan
    program: Any
    backend: str
    seed: int
    checkpoint: Path | None  # the supervised stage's final bank (composed / wrong)
    folder: Path
    stop_after_update: int | None = None  # tests: raise Interrupted after this many updates


def sizes(plan: FinetunePlan, horizon: int) -> tuple[int, int]:
    """(envs, updates): one episode per env per update, `steps` rounded up to whole updates."""
    envs = max(1, math.ceil(plan.steps_per_update / horizon))
    return envs, max(1, math.ceil(plan.steps / (envs * horizon)))


def finetune(job: FinetuneJob, on_update: Callable[[dict[str, float]], None] | None = None) -> list[dict[str, float]]:
    """Run (or resume) one PPO block; returns its learning curve (also in `folder/curve.json`)."""
    from compodsl.runtime.evaluate import metric_of
    from compodsl.runtime.train import Interrupted
    from compodsl.worlds import World

    plan, program = job.plan, job.program
    world = program.world(plan.worlds[0])
    torch.manual_seed(episode_seed(job.seed, "ppo-init", plan.name))
    bank = program.new_bank(episode_seed(job.seed, "ppo-bank", plan.name))
    if plan.init in ("composed", "wrong"):
        assert job.checkpoint is not None
        ckpt.load(bank, job.checkpoint)
    acting = world
    if plan.swap is not None:
        values = list(world.values)
        values[world.dovs.index(plan.swap[0])] = plan.swap[1]
        acting = World(world.dovs, tuple(values))
    mean = program.policy(acting, bank)
    mean.eval()  # no dropout: rollouts and updates must see one distribution
    horizon = horizon_of(program, world)
    n_envs, updates = sizes(plan, horizon)
    envs = [program.make_env(world, job.backend, shaping=plan.shaping) for _ in range(n_envs)]
    space = envs[0].observation_space.spaces
    fields = sorted(k for k, s in space.items() if np.dtype(s.dtype).kind == "f")
    critic = Critic(fields, sum(int(np.prod(space[f].shape)) for f in fields))
    half = (envs[0].action_space.high - envs[0].action_space.low) / 2.0
    model = GaussianPolicy(mean, critic, plan.std * half)
    params: list[Tensor] = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=plan.lr, betas=plan.betas)
    measures = [metric_of("object_distance", e, program) for e in envs]
    rows: list[dict[str, float]] = []
    start = 0
    last = job.folder / "last"
    if (last / "state.json").exists():
        start, rows = _restore(model, bank, opt, last)
    try:
        for u in range(start, updates):
            t0 = time.perf_counter()
            batch, row = _rollout(job, model, envs, measures, horizon, u)
            _update(job, model, opt, params, batch, u)
            row.update({"update": u, "steps": u * n_envs * horizon, "batch": n_envs * horizon,
                        "seconds": time.perf_counter() - t0})
            rows.append(row)
            _checkpoint(model, bank, program, opt, rows, u + 1, last)
            if on_update:
                on_update(row)
            if job.stop_after_update is not None and u + 1 >= job.stop_after_update:
                raise Interrupted(f"stopped after update {u + 1} of PPO block {plan.name}")
    finally:
        for e in envs:
            e.close()
    files.write_json(job.folder / "curve.json", rows)
    return rows


def horizon_of(program: Any, world: Any) -> int:
    """The world's episode length in control steps (from its lowered scene; no simulator is built)."""
    from compodsl.scene import lower

    return int(lower(program.spec, world, program.universe.name).settings.horizon)


def _rollout(job: FinetuneJob, model: GaussianPolicy, envs: list[Any], measures: list[Callable[[], float]],
             horizon: int, u: int) -> tuple[dict[str, Any], dict[str, float]]:
    """One episode in every env with the current policy: the update's batch and the curve's row."""
    plan = job.plan
    n = len(envs)
    obs_np = [e.reset(seed=episode_seed(job.seed, "ppo-reset", plan.name, u, i))[0] for i, e in enumerate(envs)]
    at_start = float(np.mean([m() for m in measures]))
    gen = torch.Generator().manual_seed(episode_seed(job.seed, "ppo-noise", plan.name, u))
    obs_steps: list[dict[str, Tensor]] = []
    acts, logps, values, rewards = [], [], [], []
    errors = np.zeros((horizon, n))
    with torch.no_grad():
        for t in range(horizon):
            obs = _stack(obs_np)
            d = model.dist(obs)
            a = d.mean + d.stddev * torch.randn(d.mean.shape, generator=gen)
            obs_steps.append(obs)
            acts.append(a)
            logps.append(d.log_prob(a).sum(-1))
            values.append(model.critic(obs))
            steps = [e.step(x) for e, x in zip(envs, a.numpy().astype(np.float32), strict=True)]
            obs_np = [st[0] for st in steps]
            rewards.append(torch.tensor([st[1] for st in steps], dtype=torch.float32))
            errors[t] = [m() for m in measures]
        last_value = model.critic(_stack(obs_np))
    v = torch.stack(values)
    r = torch.stack(rewards)
    adv = gae(r, v, last_value, plan.gamma, plan.lam)
    batch = {"obs": {k: torch.cat([o[k] for o in obs_steps]) for k in obs_steps[0]},
             "action": torch.cat(acts), "logp": torch.cat(logps), "adv": adv.reshape(-1),
             "ret": (adv + v).reshape(-1)}
    row = {"start": at_start, "cost": float(errors.mean()), "final": float(errors[-FINAL_STEPS:].mean()),
           "return": float(r.sum(0).mean()), "std": float(model.log_std.detach().exp().mean())}
    return batch, row


def gae(rewards: Tensor, values: Tensor, last_value: Tensor, gamma: float, lam: float) -> Tensor:
    """Generalised advantage estimates for [T, N] rewards and values of episodes
    that the horizon truncates (never terminate): the step after the last one
    is valued by the critic (`last_value`, [N])."""
    adv = torch.zeros_like(rewards)
    running = torch.zeros_like(last_value)
    for t in reversed(range(len(rewards))):
        nxt = last_value if t == len(rewards) - 1 else values[t + 1]
        running = rewards[t] + gamma * nxt - values[t] + gamma * lam * running
        adv[t] = running
    return adv


def _update(job: FinetuneJob, model: GaussianPolicy, opt: torch.optim.Optimizer, params: list[Tensor],
            batch: dict[str, Any], u: int) -> None:
    plan = job.plan
    total = len(batch["adv"])
    gen = torch.Generator().manual_seed(episode_seed(job.seed, "ppo-order", plan.name, u))
    for _ in range(plan.epochs):
        order = torch.randperm(total, generator=gen)
        for s in range(0, total, plan.minibatch):
            idx = order[s:s + plan.minibatch]
            if len(idx) < 2:
                continue
            obs = {k: v[idx] for k, v in batch["obs"].items()}
            d = model.dist(obs)
            logp = d.log_prob(batch["action"][idx]).sum(-1)
            adv = batch["adv"][idx]
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            ratio = (logp - batch["logp"][idx]).exp()
            surrogate = torch.min(ratio * adv, ratio.clamp(1 - plan.clip, 1 + plan.clip) * adv)
            value_loss = ((model.critic(obs) - batch["ret"][idx]) ** 2).mean()
            loss = -surrogate.mean() + 0.5 * value_loss - plan.entropy * d.entropy().sum(-1).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, 0.5)
            opt.step()


def _stack(obs: list[dict[str, np.ndarray]]) -> dict[str, Tensor]:
    return obs_tensors({k: np.stack([o[k] for o in obs]) for k in obs[0]}, batch=False)


def _checkpoint(model: GaussianPolicy, bank: Any, program: Any, opt: torch.optim.Optimizer,
                rows: list[dict[str, float]], next_update: int, folder: Path) -> None:
    def fill(tmp: Path) -> None:
        ckpt.save(bank, program, tmp)
        tensors = {f"critic.{k}": v.detach().clone().contiguous() for k, v in model.critic.state_dict().items()}
        tensors["log_std"] = model.log_std.detach().clone()
        state = opt.state_dict()
        for i, s in state["state"].items():
            for k, v in s.items():
                tensors[f"adam.{i}.{k}"] = torch.as_tensor(v).detach().clone().contiguous()
        save_file(tensors, str(tmp / "ppo.safetensors"))
        (tmp / "state.json").write_text(json.dumps({"next_update": next_update, "rows": rows,
                                                    "param_groups": state["param_groups"]}))

    files.write_folder(folder, fill)


def _restore(model: GaussianPolicy, bank: Any, opt: torch.optim.Optimizer,
             folder: Path) -> tuple[int, list[dict[str, float]]]:
    ckpt.load(bank, folder)
    meta = json.loads((folder / "state.json").read_text())
    tensors = load_file(str(folder / "ppo.safetensors"))
    model.critic.load_state_dict({k.removeprefix("critic."): v for k, v in tensors.items()
                                  if k.startswith("critic.")})
    with torch.no_grad():
        model.log_std.copy_(tensors["log_std"])
    state: dict[int, dict[str, Tensor]] = {}
    for key, v in tensors.items():
        if key.startswith("adam."):
            i, _, name = key.removeprefix("adam.").partition(".")
            state.setdefault(int(i), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    return int(meta["next_update"]), list(meta["rows"])
