"""Embedding arithmetic lowered to tensor ops (§5.3, §6.3).

`evaluate(expr, read, embeddings)` computes an IR expression on a batch:
`+ - * /` elementwise (a scalar number broadcasts), a call of a declared
embedding runs that (shared) network, `dot` and `cosine` reduce the last
dimension to one number per sample, and `dot(vector, map)` gives a heatmap.
Shapes were checked by the `type_arithmetic` pass; nothing is re-checked here.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from compodsl import ir


def evaluate(v: ir.Value, read: Callable[[ir.Ref], Tensor], embeddings: nn.ModuleDict) -> Tensor:
    if isinstance(v, ir.Ref):
        return read(v)
    if isinstance(v, ir.Number):
        return torch.tensor(float(v.value))
    if isinstance(v, ir.Neg):
        return -evaluate(v.operand, read, embeddings)
    if isinstance(v, ir.BinOp):
        return ir.BINARY_OPS[v.op](evaluate(v.left, read, embeddings), evaluate(v.right, read, embeddings))  # type: ignore[no-any-return]
    if isinstance(v, ir.Call):
        args = [evaluate(a, read, embeddings) for a in v.args]
        if v.declared:
            return embeddings[v.fn.split(".")[-1]](args)  # type: ignore[no-any-return]
        if v.fn == "dot":
            a, b = args
            if a.dim() == 2 and b.dim() == 4:  # vector . (B, H, W, C) map -> (B, H, W, 1) heatmap
                return torch.einsum("bc,bhwc->bhw", a, b).unsqueeze(-1)
            return (a * b).sum(-1)
        if v.fn == "cosine":
            return F.cosine_similarity(args[0], args[1], dim=-1)
        if v.fn == "norm":
            return args[0].norm(dim=-1)
    raise TypeError(f"cannot lower expression of kind {v.kind}")
