"""Each loss against a computation written out by hand from REFERENCE.md."""

from __future__ import annotations

import math

import torch
from lower_helpers import program

from compodsl.lower.layers import AttentionSlots
from compodsl.lower.losses import attention_entropy, constraint_losses, npairs, pair, read_batch, triplet

A = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
P = torch.tensor([[0.5, 0.5], [1.0, -1.0]])


def test_npairs_both_orders_with_lambda() -> None:
    lam = 0.1
    # a.p^T = [[0.5, 1.0], [1.0, -2.0]]
    # NPairs(a, p): i=0: -log(e^.5 / (e^.5 + e^1)); i=1: -log(e^-2 / (e^1 + e^-2))
    one = -math.log(math.exp(0.5) / (math.exp(0.5) + math.exp(1.0))) - math.log(
        math.exp(-2.0) / (math.exp(1.0) + math.exp(-2.0)))
    # p.a^T = [[0.5, 1.0], [1.0, -2.0]] transposed: rows of p against a: [[0.5, 1.0], [1.0, -2.0]]
    other = -math.log(math.exp(0.5) / (math.exp(0.5) + math.exp(1.0))) - math.log(
        math.exp(-2.0) / (math.exp(1.0) + math.exp(-2.0)))
    norms = (1 + 0.5) + (4 + 2)  # sum_i |a_i|^2 + |p_i|^2
    expected = one + lam * norms + other + lam * norms
    assert math.isclose(npairs(A, P, lam, symmetric=True).item(), expected, rel_tol=1e-6)
    assert math.isclose(npairs(A, P, lam, symmetric=False).item(), one + lam * norms, rel_tol=1e-6)


def test_npairs_order_matters_when_asymmetric() -> None:
    a = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    p = torch.tensor([[2.0, 0.0], [0.0, 1.0]])
    # a.p^T = [[2, 0], [2, 1]] ; p.a^T = [[2, 2], [0, 1]]
    ap = -math.log(math.exp(2) / (math.exp(2) + 1)) - math.log(math.exp(1) / (math.exp(2) + math.exp(1)))
    pa = -math.log(math.exp(2) / (math.exp(2) + math.exp(2))) - math.log(math.exp(1) / (1 + math.exp(1)))
    assert math.isclose(npairs(a, p, 0.0, symmetric=False).item(), ap, rel_tol=1e-6)
    assert math.isclose(npairs(p, a, 0.0, symmetric=False).item(), pa, rel_tol=1e-6)
    assert math.isclose(npairs(a, p, 0.0).item(), ap + pa, rel_tol=1e-6)


def test_triplet_with_margin() -> None:
    a = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    p = torch.tensor([[3.0, 4.0], [1.0, 2.0]])
    n = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    # sample 0: max(5 - 1 + 1, 0) = 5; sample 1: max(1 - 0 + 1, 0) = 2 -> mean 3.5
    assert math.isclose(triplet(a, p, n, margin=1.0).item(), 3.5, rel_tol=1e-6)
    # margin 0.5 and a negative far away: sample 0: max(5 - 10 + .5, 0) = 0
    far = torch.tensor([[6.0, 8.0], [1.0, 1.0]])
    assert math.isclose(triplet(a, p, far, margin=0.5).item(), (0 + 1.5) / 2, rel_tol=1e-6)


def test_pair_uses_another_reference_as_negative() -> None:
    demo = torch.tensor([[0.0, 0.0], [2.0, 0.0]])
    ref = torch.tensor([[0.0, 1.0], [2.0, 2.0]])
    # i=0: |d0-r0| = 1, |d0-r1| = sqrt(8): max(1 - 2.828 + 1, 0) = 0
    # i=1: |d1-r1| = 2, |d1-r0| = sqrt(5): max(2 - 2.236 + 1, 0) = 0.764
    expected = (0 + (2 - math.sqrt(5) + 1)) / 2
    assert math.isclose(pair(demo, ref, margin=1.0).item(), expected, rel_tol=1e-6)


def test_attention_entropy_and_slot_probabilities() -> None:
    probs = torch.tensor([[[0.5, 0.5], [1.0, 0.0]]])  # one sample, two slots
    assert math.isclose(attention_entropy(probs, weight=2.0).item(), 2.0 * math.log(2), rel_tol=1e-6)
    slot = AttentionSlots("a", slots=1, width=2, per_slot=4)
    with torch.no_grad():
        slot.weight.copy_(torch.tensor([[2.0, 0.0]]))
    # two proposals: features (3, 4) -> unit (0.6, 0.8); (0, 5) -> (0, 1); then boxes
    props = torch.tensor([[[3.0, 4.0, 0, 0, 1, 1], [0.0, 5.0, 1, 1, 2, 2]]])
    p = slot.probs(props)
    e0, e1 = math.exp(1.2), math.exp(0.0)  # w . f/|f| = 2*0.6, 0
    assert torch.allclose(p, torch.tensor([[[e0 / (e0 + e1), e1 / (e0 + e1)]]]))
    slot.train()
    soft = slot.positions(props)
    assert torch.allclose(soft, p[0, 0, 0] * torch.tensor([0.0, 0, 1, 1]) + p[0, 0, 1] * torch.tensor([1.0, 1, 2, 2]))
    slot.eval()
    assert torch.equal(slot.positions(props), torch.tensor([[0.0, 0, 1, 1]]))  # argmax box at test


def test_spec_constraints_become_losses() -> None:
    p = program("specs/cpv/crafting.compo")
    losses = {c.name: c for c in constraint_losses(p)}
    assert {c.kind for c in losses.values()} == {"behavioural_cloning", "triplet", "pair"}
    gen = torch.Generator().manual_seed(0)
    img = {k: torch.rand(4, 33, 30, 3, generator=gen) for k in
           ("episode.first.image", "episode.t.image", "episode.last.image", "ref.first.image", "ref.last.image")}
    hom = losses["homomorphism"](read_batch(img), p.bank.embeddings)
    g = p.bank.embeddings["g"]
    a = g([img["episode.first.image"], img["episode.t.image"]]) + g([img["episode.t.image"], img["episode.last.image"]])
    pos = g([img["episode.first.image"], img["episode.last.image"]])
    assert torch.allclose(hom, triplet(a, pos, None, 1.0))
