"""Each Chapter 6 loss of the CPV-Full spec against a hand computation
(thesis §6.3; REFERENCE.md): behavioural cloning, the homomorphism triplet
and the pair triplet, on a real batch, per sample in plain numpy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from compodsl_grid import GridModel

from compodsl import cpv
from compodsl.datasets import PairedDataset, build_paired
from compodsl.program import Program
from compodsl.sequences import TaskProgram

MARGIN = 1.0  # the spec's `triplet(margin = 1.0)` and `pair(margin = 1.0)`


@pytest.fixture(scope="module")
def batch(full: Program, world: GridModel) -> cpv.Batch:
    tasks = TaskProgram.from_spec(full.spec)
    assert tasks.expert is not None
    data: PairedDataset = build_paired(world, tasks.expert.family, pairs=6, seed=3, progress=False)
    # dim frames: an untrained g then maps episodes close together, so the
    # margin of 1 is not met and the triplets are non-zero (not vacuous)
    return cpv.training_batch(world, data, np.arange(6), np.random.default_rng(0), peak=0.05)


@pytest.fixture(scope="module")
def parts(full: Program, batch: cpv.Batch) -> tuple[cpv.PlanPolicy, dict[str, float]]:
    policy = cpv.PlanPolicy(full)
    losses = cpv.selected_losses(full, cpv.train_settings(full.spec, "full"))
    with torch.no_grad():
        _, out = cpv.objective(policy, losses, batch)
    return policy, out


def _g(policy: cpv.PlanPolicy, first: torch.Tensor, last: torch.Tensor) -> np.ndarray:
    with torch.no_grad():
        return policy.policy.embeddings["g"]([first, last]).numpy().astype(np.float64)


def _triplet_by_hand(a: np.ndarray, p: np.ndarray, n: np.ndarray) -> float:
    """mean_i max(|a_i - p_i| - |a_i - n_i| + margin, 0), one sample at a time."""
    per = [max(float(np.sqrt(((a[i] - p[i]) ** 2).sum())) - float(np.sqrt(((a[i] - n[i]) ** 2).sum())) + MARGIN, 0.0)
           for i in range(len(a))]
    return sum(per) / len(per)


def test_imitation_is_the_expert_actions_negative_log_likelihood(parts: tuple[cpv.PlanPolicy, dict[str, float]],
                                                                 batch: cpv.Batch) -> None:
    policy, out = parts
    with torch.no_grad():
        logits = policy(batch).numpy().astype(np.float64)
    actions = batch["demo.action"].numpy()
    nll = [np.log(np.exp(row).sum()) - row[a] for row, a in zip(logits, actions, strict=True)]
    assert out["imitation"] == pytest.approx(float(np.mean(nll)), rel=1e-5)


def test_homomorphism_is_a_triplet_on_the_split_episode(parts: tuple[cpv.PlanPolicy, dict[str, float]],
                                                        batch: cpv.Batch) -> None:
    policy, out = parts
    first, t, last = batch["episode.first.image"], batch["episode.t.image"], batch["episode.last.image"]
    anchor = _g(policy, first, t) + _g(policy, t, last)  # g(o_0, o_t) + g(o_t, o_T)
    positive = _g(policy, first, last)  # g(o_0, o_T)
    negative = np.roll(positive, -1, axis=0)  # another sample's g(o_0^j, o_T^j)
    want = _triplet_by_hand(anchor, positive, negative)
    assert want > 0.0  # untrained: the margin is not met yet, so the check is not vacuous
    assert out["homomorphism"] == pytest.approx(want, rel=1e-4)


def test_pair_pulls_a_demonstration_to_its_own_reference(parts: tuple[cpv.PlanPolicy, dict[str, float]],
                                                         batch: cpv.Batch) -> None:
    policy, out = parts
    demo = _g(policy, batch["episode.first.image"], batch["episode.last.image"])
    ref = _g(policy, batch["ref.first.image"], batch["ref.last.image"])
    want = _triplet_by_hand(demo, ref, np.roll(ref, -1, axis=0))
    assert want > 0.0
    assert out["pair"] == pytest.approx(want, rel=1e-4)


def test_the_objective_weights_each_term_once(parts: tuple[cpv.PlanPolicy, dict[str, float]]) -> None:
    _, out = parts
    assert out["total"] == pytest.approx(out["imitation"] + out["homomorphism"] + out["pair"], rel=1e-6)
