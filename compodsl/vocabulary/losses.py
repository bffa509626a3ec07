# mypy: disable-error-code="valid-type"
"""Losses: what a `constraint` compiles to, and the attention regulariser.

`constraint name: lhs ~ rhs loss L` asks the embeddings on both sides to
agree; L says how (exactly as REFERENCE.md writes them).
"""

from __future__ import annotations

from pydantic import ConfigDict, Field

from compodsl.registry import Params, register


@register("loss", "npairs")
class NPairs(Params):
    """n-pairs loss (§5.3): `Σ_i −log(e^{a_i·p_i} / Σ_j e^{a_i·p_j})
    + λ(‖a_i‖² + ‖p_i‖²)` over a batch, the other positives being negatives;
    `symmetric` also applies it with anchors and positives swapped.
    Written `npairs(lambda = 0.0005)`."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    lambda_: float = Field(default=0.0005, ge=0, alias="lambda")
    symmetric: bool = True


@register("loss", "triplet")
class Triplet(Params):
    """Triplet margin loss (§6.3): `max(‖a−p‖ − ‖a−n‖ + margin, 0)`, the
    negative `n` taken from another sample of the batch (the homomorphism
    loss: `g(o_0,o_t) + g(o_t,o_T) ~ g(o_0,o_T)`)."""

    margin: float = Field(default=1.0, gt=0)
    weight: float = Field(default=1.0, gt=0)


@register("loss", "pair")
class Pair(Params):
    """The pair loss (§6.3, after James et al.): a triplet loss pulling a
    demonstration's embedding to its reference's and away from another
    reference's."""

    margin: float = Field(default=1.0, gt=0)
    weight: float = Field(default=1.0, gt=0)


@register("loss", "attention_entropy")
class AttentionEntropy(Params):
    """Entropy of the attention distributions, `Σ_j Σ_i −p log p`, times
    `weight` (§4.4.2; cdevin/objectattention uses 1/50000)."""

    weight: float = Field(default=2e-5, ge=0)


@register("loss", "behavioural_cloning")
class BehaviouralCloning(Params):
    """Negative log-likelihood of the demonstrator's actions (§6.3: `L_IL`)."""

    weight: float = Field(default=1.0, gt=0)
