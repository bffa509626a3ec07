"""FlatParameters: one buffer for a bank's parameters, the same training arithmetic."""

from __future__ import annotations

import copy

import pytest
import torch
from lower_helpers import program, random_obs

from compodsl import checkpoint
from compodsl.lower.flat import FlatParameters


def _loss(policies: list, obs: dict) -> torch.Tensor:
    return torch.stack([pol(obs[pol.world.name]).pow(2).mean() for pol in policies]).sum()


def test_adam_over_the_flat_buffer_equals_adam_per_parameter() -> None:
    p = program("specs/modular/reach_positions.compo")
    ref = p.new_bank(seed=3).eval()
    bank = copy.deepcopy(ref)
    worlds = p.train_worlds()
    gen = torch.Generator().manual_seed(0)
    obs = {w.name: random_obs(p, w.name, 6, gen) for w in worlds}
    ref_pols = [p.policy(w, bank=ref) for w in worlds]
    pols = [p.policy(w, bank=bank) for w in worlds]
    opt_ref = torch.optim.Adam(ref.parameters(), lr=1e-2, weight_decay=0.005)
    flat = FlatParameters(bank.parameters())
    opt = flat.adam(lr=1e-2, weight_decay=0.005)
    for _ in range(4):
        opt_ref.zero_grad()
        _loss(ref_pols, obs).backward()
        opt_ref.step()
        flat.zero_grad()
        _loss(pols, obs).backward()
        opt.step()
    for (k, a), (_, b) in zip(ref.named_parameters(), bank.named_parameters(), strict=True):
        assert torch.allclose(a, b, atol=1e-6), k
    assert flat.linked()


def test_parameters_stay_the_same_objects_and_shared() -> None:
    p = program("specs/modular/reach_positions.compo")
    bank = p.new_bank(seed=0)
    before = [id(x) for x in bank.parameters()]
    flat = FlatParameters(bank.parameters())
    assert [id(x) for x in bank.parameters()] == before
    a, b = p.policy("arm3/black", bank=bank), p.policy("arm4/black", bank=bank)
    assert a.part("task") is b.part("task")
    assert flat.flat.numel() == sum(x.numel() for x in bank.parameters())


def test_a_gradient_reset_to_none_is_relinked() -> None:
    p = program("specs/modular/reach_positions.compo")
    bank = p.new_bank(seed=0).eval()
    flat = FlatParameters(bank.parameters())
    pol = p.policy("arm3/red", bank=bank)
    bank.zero_grad(set_to_none=True)  # what a stock training loop does
    assert not flat.linked()
    flat.zero_grad()
    assert flat.linked()
    pol(random_obs(p, "arm3/red", 4, torch.Generator().manual_seed(0))).sum().backward()
    assert flat.flat.grad is not None and flat.flat.grad.abs().sum() > 0


def test_a_flattened_bank_checkpoints_and_loads(tmp_path) -> None:  # type: ignore[no-untyped-def]
    p = program("specs/modular/reach_positions.compo")
    bank = p.new_bank(seed=5)
    flat = FlatParameters(bank.parameters())
    with torch.no_grad():
        flat.flat.add_(0.25)
    checkpoint.save(bank, p, tmp_path)
    fresh = p.new_bank(seed=9)
    checkpoint.load(fresh, tmp_path)
    for (k, a), (_, b) in zip(bank.state_dict().items(), fresh.state_dict().items(), strict=True):
        assert torch.equal(a, b), k


def test_a_channels_last_weight_keeps_its_layout_and_trains() -> None:
    """Each parameter keeps its strides in the buffer: a bank converted to channels_last before
    flattening still trains through the buffer (a plain `view_as` would make it contiguous)."""
    conv = torch.nn.Conv2d(3, 4, 3).to(memory_format=torch.channels_last)
    flat = FlatParameters(conv.parameters())
    assert conv.weight.is_contiguous(memory_format=torch.channels_last) and flat.linked()
    before = conv.weight.detach().clone()
    opt = flat.adam(lr=1e-2)
    flat.zero_grad()
    conv(torch.randn(2, 3, 8, 8)).square().mean().backward()
    opt.step()
    assert not torch.equal(conv.weight.detach(), before)


def test_a_parameter_with_gaps_is_refused() -> None:
    base = torch.zeros(4, 6)
    gappy = torch.nn.Parameter(base[:, ::2])  # strides (6, 2): not dense
    with pytest.raises(ValueError, match="dense"):
        FlatParameters([gappy])
