"""Constraints lowered to losses, exactly as REFERENCE.md writes them.

- n-pairs (§5.3): `NPairs(a, p) = Σ_i −log(e^{a_i·p_i} / Σ_j e^{a_i·p_j}) +
  λ(‖a_i‖² + ‖p_i‖²)`, summed over the batch as written, applied in both
  orders (`NPairs(a, p) + NPairs(p, a)`) when `symmetric`.
- triplet (§6.3): `l_tri(a, p, n) = max(‖a−p‖ − ‖a−n‖ + margin, 0)`, the
  negative of sample i being the positive of another sample (i + 1 mod B),
  averaged over the batch (the thesis gives the per-sample form).
- pair (§6.3): the same triplet on (demonstration, its reference, another
  reference): again the positive of sample i + 1.
- attention entropy (§4.4.2): `weight · Σ_j Σ_i −p log p` per sample,
  averaged over the batch.
- behavioural cloning (§6.3, L_IL): negative log-likelihood of the expert's
  actions: cross-entropy over logits for discrete actions, squared error (a
  unit Gaussian's NLL up to a constant) for continuous ones.

`constraint_losses(program)` turns every `constraint` of the spec into a
callable computing its weighted loss from a batch of named tensors.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from compodsl import ir
from compodsl.evaluate import params
from compodsl.lower.arith import evaluate

if TYPE_CHECKING:
    from compodsl.program import Program


def npairs_one_way(a: Tensor, p: Tensor, lam: float) -> Tensor:
    logits = a @ p.T  # (B, B): a_i . p_j
    nll = -torch.log_softmax(logits, dim=1).diagonal()
    return (nll + lam * (a.pow(2).sum(-1) + p.pow(2).sum(-1))).sum()


def npairs(a: Tensor, p: Tensor, lam: float = 0.0005, symmetric: bool = True) -> Tensor:
    loss = npairs_one_way(a, p, lam)
    return loss + npairs_one_way(p, a, lam) if symmetric else loss


def triplet(a: Tensor, p: Tensor, n: Tensor | None = None, margin: float = 1.0) -> Tensor:
    """mean_i max(‖a_i−p_i‖ − ‖a_i−n_i‖ + margin, 0); n defaults to p shifted by one sample."""
    if n is None:
        n = torch.roll(p, shifts=-1, dims=0)
    return F.relu((a - p).norm(dim=-1) - (a - n).norm(dim=-1) + margin).mean()


def pair(a: Tensor, p: Tensor, margin: float = 1.0) -> Tensor:
    """l_tri(g(demo), g(its reference), g(another reference))."""
    return triplet(a, p, torch.roll(p, shifts=-1, dims=0), margin)


def attention_entropy(probs: Tensor, weight: float = 2e-5) -> Tensor:
    """weight · mean over the batch of Σ_j Σ_i −p log p; probs is (B, K, N)."""
    ent = -(probs * torch.log(probs.clamp_min(1e-12))).sum(dim=(-1, -2))
    return weight * ent.mean()


def behavioural_cloning(pred: Tensor, target: Tensor) -> Tensor:
    if not target.is_floating_point():
        return F.cross_entropy(pred, target.long().reshape(-1))
    return (pred - target).pow(2).sum(-1).mean()


@dataclass(frozen=True)
class ConstraintLoss:
    """One `constraint lhs ~ rhs loss L` of the spec, ready to evaluate."""

    name: str
    kind: str
    decl: ir.Constraint
    fn: Callable[[Tensor, Tensor], Tensor]
    weight: float

    def __call__(self, read: Callable[[ir.Ref], Tensor], embeddings: nn.ModuleDict) -> Tensor:
        lhs = evaluate(self.decl.lhs, read, embeddings)
        rhs = evaluate(self.decl.rhs, read, embeddings)
        return self.weight * self.fn(lhs, rhs)


def _loss_fn(kind: str, p: Any) -> tuple[Callable[[Tensor, Tensor], Tensor], float]:
    if kind == "npairs":
        return (lambda a, b: npairs(a, b, float(p.lambda_), bool(p.symmetric))), 1.0
    if kind == "triplet":
        return (lambda a, b: triplet(a, b, None, float(p.margin))), float(p.weight)
    if kind == "pair":
        return (lambda a, b: pair(a, b, float(p.margin))), float(p.weight)
    if kind == "behavioural_cloning":
        return behavioural_cloning, float(p.weight)
    raise ValueError(f"loss `{kind}` is not a constraint loss")


def constraint_losses(program: Program) -> list[ConstraintLoss]:
    out = []
    for k in program.spec.of_kind(ir.Constraint):
        if not isinstance(k.loss, ir.Call):
            continue
        fn, weight = _loss_fn(k.loss.fn, params(k.loss, program.spec))
        out.append(ConstraintLoss(k.name, k.loss.fn, k, fn, weight))
    return out


def read_batch(batch: dict[str, Tensor]) -> Callable[[ir.Ref], Tensor]:
    """Read `episode.first.image`, `ref.last.image`, `action`... from a dict keyed by path text."""

    def read(ref: ir.Ref) -> Tensor:
        return batch[ref.text]

    return read
