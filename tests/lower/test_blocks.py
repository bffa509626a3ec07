"""Batched families on resident parameter blocks: members' weights homed as
padded stacks in the optimiser's buffer compute what the per-world loop
computes, train as the unblocked bank trains, and keep their padding zero."""

from __future__ import annotations

import copy

import pytest
import torch
from lower_helpers import ROOT, program, random_obs

import compodsl
from compodsl import checkpoint
from compodsl.lower.flat import FlatParameters, ParameterBlock
from compodsl.lower.grouped import GroupedPolicy

SPEC = "specs/modular/reach_positions.compo"


def _setup(n: int = 5, seed: int = 1):  # type: ignore[no-untyped-def]
    p = program(SPEC)
    worlds = p.train_worlds()
    gen = torch.Generator().manual_seed(seed)
    batch = {w.name: random_obs(p, w.name, n, gen) for w in worlds}
    targets = {w.name: torch.randn(n, p.compilation.need_shapes().action_size(w), generator=gen) for w in worlds}
    return p, worlds, batch, targets


def _loss(out: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.stack([((out[w] - targets[w]) ** 2).mean() for w in out]).sum()


def _blocked(p, worlds, bank):  # type: ignore[no-untyped-def]
    grouped = GroupedPolicy(p, worlds, bank, strategy="batch")
    flat = FlatParameters(bank.parameters(), blocks=grouped.parameter_blocks())
    return grouped, flat


def test_both_layouts_are_used_and_resident() -> None:
    """The task family's members are equal in shape (plain stacks); the robot
    family's first layer is narrower for 3-joint arms in its columns only
    (a transposed stack) and its last layer in its rows only (a plain stack)."""
    p, worlds, _, _ = _setup()
    grouped, _ = _blocked(p, worlds, p.new_bank(seed=0))
    task, robot = grouped.batched["task"], grouped.batched["robot"]
    assert task is not None and robot is not None
    assert task.resident() and robot.resident()
    weights = [b for b in robot.blocks() if b.params[0].dim() == 2]
    assert [b.transposed for b in weights] == [True, False, False]
    assert not any(b.transposed for b in task.blocks())
    assert all(p.is_contiguous() or p.t().is_contiguous() for b in robot.blocks() for p in b.params)


def test_resident_outputs_and_gradients_equal_the_loop() -> None:
    p, worlds, batch, targets = _setup()
    ref = p.new_bank(seed=0).eval()  # dropout off: masks are random in either execution
    bank = copy.deepcopy(ref)
    loop = {w.name: p.policy(w, bank=ref)(batch[w.name]) for w in worlds}
    _loss(loop, targets).backward()
    grouped, flat = _blocked(p, worlds, bank)
    assert all(bf is not None and bf.resident() for bf in grouped.batched.values())
    flat.zero_grad()
    out = grouped(batch)
    _loss(out, targets).backward()
    for w in worlds:
        assert torch.allclose(out[w.name], loop[w.name], atol=1e-6, rtol=0), w.name
    for (k, a), (_, b) in zip(ref.named_parameters(), bank.named_parameters(), strict=True):
        assert a.grad is not None and b.grad is not None, k
        assert torch.allclose(b.grad, a.grad, atol=1e-6, rtol=1e-5), k


def test_resident_training_equals_unblocked_training_and_padding_stays_zero() -> None:
    """Four AdamW steps in train mode (dropout on, same seeds: the same masks,
    since both run the same batched family) give the same weights."""
    p, worlds, batch, targets = _setup()
    ref = p.new_bank(seed=0).train()
    bank = copy.deepcopy(ref)
    plain = GroupedPolicy(p, worlds, ref, strategy="batch")
    flat_ref = FlatParameters(ref.parameters())
    grouped, flat = _blocked(p, worlds, bank)
    opts = [torch.optim.AdamW([f.flat], lr=1e-2, weight_decay=0.005, fused=True) for f in (flat_ref, flat)]
    for step in range(4):
        for pol, f, opt in ((plain, flat_ref, opts[0]), (grouped, flat, opts[1])):
            torch.manual_seed(step)
            f.zero_grad()
            _loss(pol(batch), targets).backward()
            opt.step()
    for (k, a), (_, b) in zip(ref.named_parameters(), bank.named_parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-5), k
    for block in flat.blocks:
        assert block.data is not None
        real = torch.zeros_like(block.data, dtype=torch.bool)
        for m, prm in enumerate(block.params):
            block._slot(real[m], prm).fill_(True)  # the member's slot, in either layout
        assert (block.data[~real] == 0).all()
        assert block.grad is not None and (block.grad[~real] == 0).all()


def test_an_unlinked_member_falls_back_to_stacking() -> None:
    """A member whose weight was re-homed elsewhere (here: replaced) no longer
    reads from the block; the family stacks again and still equals the loop."""
    p, worlds, batch, _ = _setup()
    bank = p.new_bank(seed=0).eval()
    grouped, _ = _blocked(p, worlds, bank)
    red = bank.member("task", "red")
    first = next(iter(red.parameters()))
    with torch.no_grad():
        first.data = first.data.clone() + 0.5
    task = grouped.batched["task"]
    assert task is not None and not task.resident()
    out = grouped(batch)
    for w in worlds:
        assert torch.allclose(out[w.name], p.policy(w, bank=bank)(batch[w.name]), atol=1e-6, rtol=0), w.name


def test_a_blocked_bank_checkpoints_and_loads(tmp_path) -> None:  # type: ignore[no-untyped-def]
    p, worlds, batch, _ = _setup()
    bank = p.new_bank(seed=0).eval()
    grouped, _ = _blocked(p, worlds, bank)
    before = grouped(batch)
    checkpoint.save(bank, p, tmp_path / "ck")
    other = p.new_bank(seed=5).eval()
    other_grouped, _ = _blocked(p, worlds, other)
    checkpoint.load(other, tmp_path / "ck")  # copies into the blocks: they stay linked
    assert all(bf is not None and bf.resident() for bf in other_grouped.batched.values())
    after = other_grouped(batch)
    for w in worlds:
        assert torch.equal(before[w.name], after[w.name]), w.name


def test_autocast_steps_on_blocks_close_to_float32() -> None:
    p, worlds, batch, targets = _setup()
    bank = p.new_bank(seed=0).eval()
    grouped, flat = _blocked(p, worlds, bank)
    flat.zero_grad()
    _loss(grouped(batch), targets).backward()
    assert flat.flat.grad is not None
    ref = flat.flat.grad.clone()
    flat.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = grouped(batch)
    _loss({k: v.float() for k, v in out.items()}, targets).backward()
    assert flat.flat.grad.dtype == torch.float32
    assert torch.allclose(flat.flat.grad, ref, atol=0.05 * float(ref.abs().max()))


def test_blocks_refuse_what_they_cannot_hold() -> None:
    w = torch.nn.Parameter(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="does not fit"):
        ParameterBlock((w,), (1, 3, 3))
    with pytest.raises(ValueError, match="cannot hold"):
        ParameterBlock((w, w), (1, 4, 3))
    b = torch.nn.Parameter(torch.zeros(4))
    with pytest.raises(ValueError, match="only a block of 2-d"):
        ParameterBlock((b,), (1, 4), transposed=True)
    other = torch.nn.Parameter(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="among the parameters"):
        FlatParameters([w], blocks=[ParameterBlock((other,), (1, 4, 3))])


def test_training_follows_the_same_trajectory_under_every_strategy() -> None:
    """Dropout in a batched family draws, member by member, the masks that one
    call per member draws under gather/scatter: train-mode steps with
    `gather` and with `auto` on resident blocks give the same weights. (SGD:
    Adam's normalisation would turn float-order noise in near-zero gradients
    into steps of the learning rate.)"""
    p, worlds, batch, targets = _setup(n=25)  # large enough that one draw over all members differs
    ref = p.new_bank(seed=0).train()
    bank = copy.deepcopy(ref)
    gather = GroupedPolicy(p, worlds, ref, strategy="gather")
    flat_ref = FlatParameters(ref.parameters())
    auto = GroupedPolicy(p, worlds, bank)
    flat = FlatParameters(bank.parameters(), blocks=auto.parameter_blocks())
    assert auto.batched["task"] is not None and auto.batched["task"].resident()
    opts = [torch.optim.SGD([f.flat], lr=0.05) for f in (flat_ref, flat)]
    for pol, f, opt in ((gather, flat_ref, opts[0]), (auto, flat, opts[1])):
        torch.manual_seed(0)  # once: a draw of the wrong size would shift every later step's masks
        for _ in range(4):
            f.zero_grad()
            _loss(pol(batch), targets).backward()
            opt.step()
    for (k, a), (_, b) in zip(ref.named_parameters(), bank.named_parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-5), k


def _squared_error_sum(out: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.stack([((out[w] - targets[w]) ** 2).sum() for w in out]).sum()


@pytest.mark.parametrize("strategy", ["gather", "batch"])
def test_squared_error_equals_the_loop_on_uneven_batches(strategy: str) -> None:
    """`GroupedPolicy.squared_error` takes the error on the root's padded output
    (padded rows dropped, padded action columns zero): value and gradients equal
    the per-world loop's sum of squared errors, with members serving different
    sample counts and arms of 3 and 4 joints."""
    p = program(SPEC)
    worlds = p.train_worlds()
    gen = torch.Generator().manual_seed(3)
    batch = {w.name: random_obs(p, w.name, 2 + 3 * i, gen) for i, w in enumerate(worlds)}
    targets = {w.name: torch.randn(2 + 3 * i, p.compilation.need_shapes().action_size(w), generator=gen)
               for i, w in enumerate(worlds)}
    ref = p.new_bank(seed=0).eval()
    bank = copy.deepcopy(ref)
    want = _squared_error_sum({w.name: p.policy(w, bank=ref)(batch[w.name]) for w in worlds}, targets)
    want.backward()
    grouped = GroupedPolicy(p, worlds, bank, strategy=strategy)  # type: ignore[arg-type]
    flat = FlatParameters(bank.parameters(), blocks=grouped.parameter_blocks())
    flat.zero_grad()
    got = grouped.squared_error(batch, targets)
    got.backward()
    assert (grouped.batched["robot"] is not None) == (strategy == "batch")
    assert torch.allclose(got, want, rtol=1e-6), (float(got), float(want))
    for (k, a), (_, b) in zip(ref.named_parameters(), bank.named_parameters(), strict=True):
        assert a.grad is not None and b.grad is not None, k
        assert torch.allclose(b.grad, a.grad, atol=1e-5, rtol=1e-5), k


def test_one_node_chain_equals_layer_by_layer_with_tanh_and_input_gradients(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A resident family runs as one autograd node (`_Chain`) with a hand-written
    backward. Against the same family run layer by layer (`chain = None`): equal
    outputs, weight gradients and observation gradients (the observations require
    one, so the joins pass gradients out), through tanh and dropout in train mode."""
    monkeypatch.setenv("COMPODSL_PATH", str(ROOT / "specs"))
    text = (ROOT / SPEC).read_text()
    text = (text.replace('"../lib/', '"lib/').replace('"reach_colors.compo"', '"modular/reach_colors.compo"')
            .replace("-> action = nets.robot_head", "-> action = tanh_head")
            + "arch tanh_head(z, state) {\n  concat state -> dense 80 -> tanh -> dense 80 -> relu -> action\n}\n")
    (tmp_path / "tanh.compo").write_text(text)
    p = compodsl.compile(tmp_path / "tanh.compo")
    worlds = p.train_worlds()
    gen = torch.Generator().manual_seed(4)
    results = []
    for chained in (True, False):
        batch = {w.name: {k: v.clone().requires_grad_() for k, v in random_obs(p, w.name, 6, gen).items()}
                 for w in worlds}
        gen.manual_seed(4)
        bank = p.new_bank(seed=0).train()
        grouped = GroupedPolicy(p, worlds, bank, strategy="batch")
        flat = FlatParameters(bank.parameters(), blocks=grouped.parameter_blocks())
        for bf in grouped.batched.values():
            assert bf is not None and bf.resident() and bf.chain is not None
            if not chained:
                bf.chain = None
        flat.zero_grad()
        torch.manual_seed(0)
        out = grouped(batch)
        _squared_error_sum(out, {w: torch.ones_like(y) for w, y in out.items()}).backward()
        assert flat.flat.grad is not None
        results.append((out, flat.flat.grad.clone(), {(w, k): v.grad for w, o in batch.items() for k, v in o.items()}))
    (out_a, grad_a, obs_a), (out_b, grad_b, obs_b) = results
    for w in out_a:
        assert torch.allclose(out_a[w], out_b[w], atol=1e-6), w
    assert torch.allclose(grad_a, grad_b, atol=1e-5, rtol=1e-5)
    assert obs_a.keys() == obs_b.keys()
    used = {k for k, g in obs_a.items() if g is not None}
    assert {f for _, f in used} == {"blocks", "ee", "qpos", "qvel"}  # the fields the modules read
    for k, g in obs_a.items():
        assert (g is None) == (obs_b[k] is None), k
        assert g is None or torch.allclose(g, obs_b[k], atol=1e-6), k
