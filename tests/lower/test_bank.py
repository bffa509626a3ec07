"""The ModuleBank shares by identity; grouped execution equals the per-world
loop in outputs and gradients; a world's policy exports with torch.export."""

from __future__ import annotations

import pytest
import torch
from lower_helpers import program, random_obs

from compodsl.lower.grouped import GroupedPolicy


def test_the_task_module_is_the_same_object_in_every_world() -> None:
    p = program("specs/modular/reach_colors.compo")
    a, b = p.policy("arm3/black"), p.policy("arm4/black")
    assert a.part("task") is b.part("task") is p.bank.member("task", "black")
    pa = dict(a.named_parameters())
    pb = dict(b.named_parameters())
    for name, param in pa.items():
        if name.startswith("parts.task."):
            assert param is pb[name]
    assert a.part("robot") is not b.part("robot")
    assert len(p.bank.members) == 7  # 3 robots + 4 tasks, not 12 worlds' copies


def test_seeds_are_per_member() -> None:
    p, q = program("specs/modular/reach_positions.compo", seed=0), program("specs/modular/reach_positions.compo", seed=1)
    same = program("specs/modular/reach_positions.compo", seed=0)
    w0 = next(iter(p.bank.member("task", "red").parameters()))
    assert torch.equal(w0, next(iter(same.bank.member("task", "red").parameters())))
    assert not torch.equal(w0, next(iter(q.bank.member("task", "red").parameters())))


def _loop_vs_grouped(path: str, strategy: str, n: int) -> None:
    p = program(path)
    bank = p.bank.eval()  # dropout off: masks are random in either execution
    worlds = p.train_worlds()
    gen = torch.Generator().manual_seed(1)
    batch = {w.name: random_obs(p, w.name, n, gen) for w in worlds}

    def loss(out: dict[str, torch.Tensor]) -> torch.Tensor:
        return sum(((out[w] - targets[w]) ** 2).mean() for w in out)  # type: ignore[return-value]

    loop = {w.name: p.policy(w)(batch[w.name]) for w in worlds}
    targets = {w: torch.randn(y.shape, generator=gen) for w, y in loop.items()}
    loss(loop).backward()
    grads_loop = {k: v.grad.clone() for k, v in bank.named_parameters() if v.grad is not None}
    bank.zero_grad(set_to_none=True)
    grouped = GroupedPolicy(p, worlds, bank, strategy=strategy)  # type: ignore[arg-type]
    out = grouped(batch)
    loss(out).backward()
    for w in worlds:
        assert torch.allclose(out[w.name], loop[w.name], atol=1e-6, rtol=0), w.name
    grads = {k: v.grad for k, v in bank.named_parameters() if v.grad is not None}
    assert grads.keys() == grads_loop.keys()
    for k in grads:
        assert torch.allclose(grads[k], grads_loop[k], atol=1e-6, rtol=1e-5), k


@pytest.mark.parametrize("strategy", ["gather", "batch", "auto"])
def test_grouped_equals_loop_state(strategy: str) -> None:
    _loop_vs_grouped("specs/modular/reach_positions.compo", strategy, 5)


@pytest.mark.parametrize("strategy", ["gather", "auto"])
def test_grouped_equals_loop_image(strategy: str) -> None:
    _loop_vs_grouped("specs/modular/reach_colors.compo", strategy, 2)


@pytest.mark.parametrize("strategy", ["gather", "batch"])
def test_grouped_equals_loop_with_embedding_arithmetic(strategy: str) -> None:
    _loop_vs_grouped("specs/cpv/crafting.compo", strategy, 3)


def test_uneven_batches_pad_rows_and_widths() -> None:
    """Worlds with different sample counts (members padded to the busiest) and
    robots with different joint counts (inputs and actions padded) still equal the loop."""
    p = program("specs/modular/reach_positions.compo")
    bank = p.bank.eval()
    worlds = p.train_worlds()
    gen = torch.Generator().manual_seed(2)
    batch = {w.name: random_obs(p, w.name, 2 + 3 * i, gen) for i, w in enumerate(worlds)}
    grouped = GroupedPolicy(p, worlds, bank, strategy="batch")
    assert grouped.batched["task"] is not None and grouped.batched["robot"] is not None
    out = grouped(batch)
    for w in worlds:
        assert torch.allclose(out[w.name], p.policy(w)(batch[w.name]), atol=1e-6, rtol=0), w.name


def test_which_families_batch() -> None:
    """Linear families batch; convolutional ones fall back to gather/scatter."""
    q = program("specs/modular/reach_positions.compo")
    state = GroupedPolicy(q, q.train_worlds(), q.bank, strategy="auto")
    assert {f for f, b in state.batched.items() if b is not None} == {"task", "robot"}
    p = program("specs/modular/reach_colors.compo")
    image = GroupedPolicy(p, p.train_worlds(), p.bank, strategy="auto")
    assert image.batched["task"] is None  # convolutions
    assert image.per_world == {"task": True, "robot": False}  # images: one call per world's block
    [member, _] = image.groups["task"][0]  # ... then the dense layers once on the member's rows
    assert member.image_part is not None
    assert [type(m).__name__ for m in member.image_part[0]][-1] == "SpatialSoftmax"
    assert GroupedPolicy(p, p.train_worlds(), p.bank, strategy="gather").batched == {"task": None, "robot": None}
    assert GroupedPolicy(q, q.train_worlds(), q.bank).strategy == "auto"  # the default


@pytest.mark.parametrize("spec", ["specs/modular/reach_positions.compo", "specs/modular/reach_colors.compo"])
def test_torch_export_of_one_world(spec: str) -> None:
    p = program(spec)
    pol = p.policy("arm4/black").eval()
    obs = random_obs(p, "arm4/black", 2, torch.Generator().manual_seed(0))
    exported = torch.export.export(pol, (obs,))
    out = exported.module()(obs)
    assert torch.allclose(out, pol(obs), atol=1e-6)
    assert out.shape == (2, 4)


def test_batching_pays_only_for_small_even_batches() -> None:
    p = program("specs/modular/reach_positions.compo")
    grouped = GroupedPolicy(p, p.train_worlds(), p.bank, strategy="auto")
    task = grouped.batched["task"]
    assert task is not None
    assert task.pays([75, 75, 75, 50])  # 25 samples per world
    assert not task.pays([768, 768, 768, 512])  # compute-bound: one product per member
    assert not task.pays([100, 1, 1, 1])  # mostly padding
