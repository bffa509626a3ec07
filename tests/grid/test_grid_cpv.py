"""Plan-vector models from the crafting specs: batches by path, composition,
the spec's losses, training, and the Table 6.1 rollouts."""

from __future__ import annotations

import glob
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from compodsl_grid import GridModel
from grid_helpers import ROOT

from compodsl import cpv
from compodsl.datasets import PairedDataset, build_paired
from compodsl.errors import CompoError
from compodsl.lower.losses import constraint_losses
from compodsl.program import Program, compile
from compodsl.sequences import CompositionSetting, SequenceSetting, TaskProgram

SPECS = sorted(glob.glob(str(ROOT / "specs" / "cpv" / "crafting*.compo")))


@pytest.fixture(scope="module")
def tasks(full: Program) -> TaskProgram:
    return TaskProgram.from_spec(full.spec)


@pytest.fixture(scope="module")
def data(world: GridModel, tasks: TaskProgram) -> PairedDataset:
    assert tasks.expert is not None
    return build_paired(world, tasks.expert.family, pairs=24, seed=0, progress=False)


def test_a_batch_holds_each_path_the_spec_reads(world: GridModel, data: PairedDataset) -> None:
    pairs = np.array([0, 3, 5])
    b = cpv.training_batch(world, data, pairs, np.random.default_rng(0), swap=False)
    assert b["obs.image"].shape == (3, 33, 30, 3) and b["demo.action"].shape == (3,)
    for j, i in enumerate(pairs):
        states, actions = data.demo(int(i))
        assert torch.equal(b["episode.first.image"][j], cpv.frames(world, states.take([0]))[0])
        assert torch.equal(b["episode.last.image"][j], cpv.frames(world, states.take([len(states) - 1]))[0])
        assert torch.equal(b["ref.first.image"][j], cpv.frames(world, data.ref_first.take([int(i)]))[0])
        # the observed step has the demonstrated action
        t = next(k for k in range(len(actions)) if torch.equal(b["obs.image"][j], cpv.frames(world, states.take([k]))[0]))
        assert b["demo.action"][j] == actions[t]


def test_pairs_are_used_either_way_round(world: GridModel, data: PairedDataset) -> None:
    pairs = np.arange(len(data))
    b = cpv.training_batch(world, data, pairs, np.random.default_rng(1))
    flipped = 0
    for j, i in enumerate(pairs):
        demo, _ = data.demo(int(i))
        ref, ref_actions = data.reference(int(i))
        as_given = torch.equal(b["episode.first.image"][j], cpv.frames(world, demo.take([0]))[0])
        if not as_given:  # the reference is imitated, the demonstration shown
            flipped += 1
            assert torch.equal(b["episode.first.image"][j], cpv.frames(world, ref.take([0]))[0])
            assert torch.equal(b["ref.last.image"][j], cpv.frames(world, demo.take([len(demo) - 1]))[0])
            assert int(b["demo.action"][j]) in ref_actions.tolist()
    assert 0 < flipped < len(pairs)


def test_every_variant_builds_its_policy_from_the_spec(world: GridModel, data: PairedDataset) -> None:
    b = cpv.training_batch(world, data, np.arange(4), np.random.default_rng(1))
    sizes = {}
    for path in SPECS:
        policy = cpv.PlanPolicy(compile(path))
        assert policy(b).shape == (4, 6)
        sizes[Path(path).stem] = sum(p.numel() for p in policy.parameters())
    # the CPV variants differ only in their losses: one architecture
    assert len({sizes[n] for n in ("crafting", "crafting_plain", "crafting_hom", "crafting_pair")}) == 1
    assert sizes["crafting_naive"] < sizes["crafting"]  # no plan-vector network


def test_the_policy_reads_the_episode_start_and_the_current_frame_apart(full: Program, world: GridModel,
                                                                         data: PairedDataset) -> None:
    policy = cpv.PlanPolicy(full)
    b = cpv.training_batch(world, data, np.arange(4), np.random.default_rng(2))
    moved = dict(b, **{"episode.first.image": b["episode.last.image"]})
    assert not torch.allclose(policy(b), policy(moved))


def test_composition_sums_the_references_plan_vectors(full: Program, world: GridModel, data: PairedDataset) -> None:
    policy = cpv.PlanPolicy(full)
    g = policy.policy.embeddings["g"]
    b = cpv.training_batch(world, data, np.arange(3), np.random.default_rng(3))
    other = cpv.training_batch(world, data, np.arange(3, 6), np.random.default_rng(4))
    composed = dict(b)
    for k in ("ref.first.image", "ref.last.image"):
        composed[k] = torch.stack([b[k], other[k]], dim=1)
    plan = (g([b["ref.first.image"], b["ref.last.image"]]) + g([other["ref.first.image"], other["ref.last.image"]])
            - g([b["episode.first.image"], b["obs.image"]]))
    head = policy.policy.parts["policy"]
    with torch.no_grad():
        assert torch.allclose(policy(composed), head([b["obs.image"], plan]), atol=1e-5)


def test_a_model_without_a_plan_vector_composes_by_averaging_frames(world: GridModel, data: PairedDataset) -> None:
    naive = cpv.PlanPolicy(compile(ROOT / "specs" / "cpv" / "crafting_naive.compo"))
    b = cpv.training_batch(world, data, np.arange(2), np.random.default_rng(5))
    composed = dict(b, **{k: torch.stack([b[k], b[k]], dim=1) for k in ("ref.first.image", "ref.last.image")})
    with torch.no_grad():
        assert torch.allclose(naive(composed, combine="mean"), naive(b), atol=1e-6)
    with pytest.raises(CompoError, match="cannot be summed"):
        naive(composed, combine="sum")


def test_the_objective_is_the_sum_of_the_spec_constraints(full: Program, world: GridModel,
                                                          data: PairedDataset) -> None:
    policy = cpv.PlanPolicy(full)
    losses = constraint_losses(full)
    assert [c.name for c in losses] == ["imitation", "homomorphism", "pair"]
    b = cpv.training_batch(world, data, np.arange(8), np.random.default_rng(6))
    total, parts = cpv.objective(policy, losses, b)
    with torch.no_grad():
        ce = F.cross_entropy(policy(b), b["demo.action"])
    assert parts["imitation"] == pytest.approx(float(ce), rel=1e-5)
    assert parts["total"] == pytest.approx(parts["imitation"] + parts["homomorphism"] + parts["pair"], rel=1e-5)
    # each embedding call on the same inputs runs once per batch, with the same result as running them all
    emb = policy.policy.embeddings
    with torch.no_grad():
        read = dict(b, action=policy(b))
        plain = {c.name: float(c(lambda r: read[r.text], emb)) for c in losses}
    assert plain == pytest.approx({k: v for k, v in parts.items() if k != "total"}, rel=1e-5)
    g = emb["g"]
    runs = []
    hook = g.register_forward_hook(lambda *args: runs.append(1))
    cpv.objective(policy, losses, b)
    hook.remove()
    assert len(runs) == 4  # g(ref), g(o_0, o_t), g(o_t, o_T), g(o_0, o_T); seven calls in the spec


def test_training_on_the_spec_losses_lowers_them(full: Program, world: GridModel, data: PairedDataset) -> None:
    policy = cpv.PlanPolicy(compile(full.spec, seed=1))
    settings = cpv.train_settings(full.spec, "quick").model_copy(update={"batch": 8, "validation": 0.0})
    result = cpv.train(policy, world, data, settings, seed=0, steps=40)
    first = np.mean([x["total"] for x in result.losses[:5]])
    last = np.mean([x["total"] for x in result.losses[-5:]])
    assert last < 0.8 * first


def test_budgets_override_the_train_block(full: Program) -> None:
    quick, whole = cpv.train_settings(full.spec, "quick"), cpv.train_settings(full.spec, "full")
    assert (quick.demos, quick.epochs) == (200, 1) and (whole.demos, whole.epochs) == (40000, 24)
    assert [c.target for c in quick.constraints] == ["imitation", "homomorphism", "pair"]
    with pytest.raises(CompoError, match="no budget `huge`") as e:
        cpv.train_settings(full.spec, "huge")
    assert "its budgets: quick, full" in str(e.value)
    with pytest.raises(CompoError, match="no budget `qiuck`") as e:
        cpv.train_settings(full.spec, "qiuck")
    assert "`quick`" in str(e.value.diagnostics[0].hint)


@pytest.mark.parametrize("case", ["four_skills", "one_plus_one", "two_two"])
def test_rollouts_succeed_exactly_when_the_references_changes_are_reproduced(case: str, world: GridModel,
                                                                             tasks: TaskProgram) -> None:
    setting = {s.name: s for s in tasks.settings}[case]
    eps = cpv.episodes(world, setting, 12, seed=7)
    if isinstance(setting, CompositionSetting):
        assert all(len(t) == 2 for t in eps.tasks)
    else:
        assert isinstance(setting, SequenceSetting) and all(len(t[0]) == 4 for t in eps.tasks)
    expert = cpv.rollout(world, eps, cpv.ExpertActor(world, eps), setting.horizon)
    idle = cpv.rollout(world, eps, lambda b, s, live: np.full(len(live), 4, np.int64), setting.horizon)
    assert expert.mean() >= 0.9  # the planner, told the tasks, reproduces them
    assert not idle.any()  # standing still reproduces nothing


def test_a_quick_budget_run_trains_and_evaluates_every_setting(full: Program, world: GridModel,
                                                                tasks: TaskProgram, tmp_path: Path) -> None:
    from compodsl.datasets import load_or_build

    settings = cpv.train_settings(full.spec, "quick")
    assert tasks.expert is not None
    data = load_or_build(full.spec, world, tasks.expert.family, settings.demos, seed=0, root=tmp_path,
                         noise=tasks.expert.noise, progress=False)
    policy = cpv.PlanPolicy(full)
    result = cpv.train(policy, world, data, settings)
    assert result.steps == (len(data) - round(0.1 * len(data))) // settings.batch
    assert {s.name for s in tasks.settings} == {"four_skills", "eight_skills", "sixteen_skills", "one_plus_one",
                                                "two_two", "four_four"}
    # one "n skills" and one "a + b" setting (the longer horizons only cost time)
    rates = {s.name: cpv.success_rate(world, s, cpv.policy_actor(policy, getattr(s, "combine", "sum")),
                                      episodes_n=4, seed=1) for s in tasks.settings
             if s.name in ("four_skills", "one_plus_one")}
    assert len(rates) == 2 and all(0.0 <= r <= 100.0 for r in rates.values())


def test_the_trainer_steps_the_optimizer_the_spec_writes(full: Program, world: GridModel, data: PairedDataset) -> None:
    from compodsl.vocabulary.types import CallValue

    base = cpv.train_settings(full.spec, "quick").model_copy(update={"batch": 8, "validation": 0.0})
    adam = base.model_copy(update={"optimizer": CallValue("adam", "optimizer", kwargs={
        "lr": 0.002, "weight_decay": 0.01, "betas": (0.8, 0.99)})})
    opt = cpv.Trainer(cpv.PlanPolicy(full), world, data, adam, seed=0).opt
    assert isinstance(opt, torch.optim.Adam)
    group = opt.param_groups[0]
    assert (group["lr"], group["weight_decay"], tuple(group["betas"])) == (0.002, 0.01, (0.8, 0.99))

    # SGD without momentum keeps no state tensors: a resumed trainer still continues exactly
    sgd = base.model_copy(update={"optimizer": CallValue("sgd", "optimizer", kwargs={"lr": 0.01})})

    def trainer(bank_seed: int = 3) -> cpv.Trainer:
        return cpv.Trainer(cpv.PlanPolicy(full, bank=full.new_bank(bank_seed)), world, data, sgd, seed=0, steps=6)

    whole = trainer()
    assert isinstance(whole.opt, torch.optim.SGD) and whole.opt.param_groups[0]["momentum"] == 0.0
    whole.run(6)
    first = trainer()
    first.run(3)
    tensors, meta = first.state()
    weights = {k: v.clone() for k, v in first.policy.state_dict().items()}
    resumed = trainer(bank_seed=4)
    resumed.policy.load_state_dict(weights)
    resumed.load_state(tensors, meta)
    resumed.run(6)
    for k, v in whole.policy.state_dict().items():
        assert torch.equal(v, resumed.policy.state_dict()[k]), k


def test_bf16_precision_runs_the_forward_under_autocast(full: Program, world: GridModel, data: PairedDataset) -> None:
    settings = cpv.train_settings(full.spec, "quick").model_copy(update={"batch": 8, "validation": 0.0})
    parts = {}
    for precision in ("fp32", "bf16"):
        t = cpv.Trainer(cpv.PlanPolicy(full, bank=full.new_bank(2)), world, data, settings, seed=0,
                        precision=precision)
        parts[precision] = t.run(1)[0]
        assert all(p.dtype == torch.float32 for p in t.policy.parameters())  # weights stay float32
    # the same weights and batch: bf16 changes the losses a little, not their size
    for name in ("imitation", "homomorphism", "pair"):
        a, b = parts["fp32"][name], parts["bf16"][name]
        assert a != b and b == pytest.approx(a, rel=0.05, abs=1e-3), name
