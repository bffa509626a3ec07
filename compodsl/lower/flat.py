"""One buffer for all of a bank's parameters, and one for their gradients.

Adam over the ~40 small tensors of a module bank spends most of its time in
per-tensor bookkeeping: about 0.5 ms per step on these cores, a fifth of a
grouped training step. Over one buffer the same update costs about 0.06 ms.
`FlatParameters` moves each parameter's storage (and its gradient's) into a
slice of one shared buffer: the `Parameter` objects stay the same objects, so
sharing by identity, `state_dict` and checkpoints are unchanged, and the
optimiser steps the single buffer, which is the same arithmetic element by
element.

Autograd accumulates into an existing `.grad` in place, so gradients land in
the flat buffer as long as nobody sets them to `None`: zero them with
`FlatParameters.zero_grad`, which also re-links any gradient that was reset.

**Blocks.** A batched family (`compodsl.lower.batched`) runs its members'
layer as one product over their weights stacked (members, out, in). Stacking
and zero-padding them every step, and handing each member its slice of the
gradient back, cost about as much as the batching saves. A `ParameterBlock`
asks for those members' tensors to live *as* such a stack: member m's weight
is the slice `[m, :out_m, :in_m]` of one zero-padded block inside the buffer,
so the family reads the whole block as one view and accumulates its gradient
into the gradient block in one call. The padding stays zero: nothing but the
optimiser writes it, and its gradient is zero (padded inputs are zero, padded
outputs are never read), which Adam and AdamW map to no change.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn


def _dense(p: Tensor) -> bool:
    """Whether p's elements fill exactly numel() consecutive slots in some order of its dims."""
    order = sorted(range(p.dim()), key=lambda d: p.stride(d))
    expected = 1
    for d in order:
        if p.size(d) != 1 and p.stride(d) != expected:
            return False
        expected *= p.size(d)
    return True


@dataclass(eq=False)
class ParameterBlock:
    """Members' tensors laid out as the leading slices of one zero-padded stack:
    `params[m]` becomes `stack[m, :rows, :cols]` (2-d parameters, `shape` (M, R, C))
    or `stack[m, :n]` (1-d, `shape` (M, N)). With `transposed`, the block is stored
    as (M, C, R) and each member's weight is `data[m, :cols, :rows].t()`: a member
    narrower only in its columns then still fills a dense run of the buffer (a
    strided slice would not, and autograd warns on such parameters). `data` and
    `grad` (in storage layout) are set by the `FlatParameters` that homes the block."""

    params: tuple[Tensor, ...]  # parameters
    shape: tuple[int, ...]
    transposed: bool = False
    data: Tensor | None = field(default=None, repr=False)
    grad: Tensor | None = field(default=None, repr=False)
    _homed: tuple[tuple[Tensor, Tensor, int], ...] = field(default=(), repr=False)  # (param, grad, data_ptr)

    def __post_init__(self) -> None:
        if len(self.shape) != self.params[0].dim() + 1 or self.shape[0] != len(self.params):
            raise ValueError(f"a block of shape {self.shape} cannot hold {len(self.params)} "
                             f"{self.params[0].dim()}-d parameters")
        for p in self.params:
            if p.dim() != len(self.shape) - 1 or any(n > cap for n, cap in zip(p.shape, self.shape[1:], strict=True)):
                raise ValueError(f"a parameter of shape {tuple(p.shape)} does not fit a block slot {self.shape[1:]}")
        if self.transposed and len(self.shape) != 3:
            raise ValueError("only a block of 2-d parameters can be transposed")

    @property
    def storage_shape(self) -> tuple[int, ...]:
        m, *rest = self.shape
        return (m, *reversed(rest)) if self.transposed else self.shape

    def bound(self) -> bool:
        """Whether every member still lives in this block, gradient included (so a
        product over `data` computes theirs, and writes into `grad` reach theirs)."""
        if not self._homed:
            return False
        for p, grad, ptr in self._homed:
            if p.grad is not grad or p.data_ptr() != ptr:
                return False
        return True

    def _slot(self, t: Tensor, p: Tensor) -> Tensor:
        if self.transposed:
            return t[: p.shape[1], : p.shape[0]].t()
        return t[tuple(slice(0, n) for n in p.shape)]

    def _home(self, data: Tensor, grad: Tensor) -> None:
        self.data, self.grad = data, grad
        for m, p in enumerate(self.params):
            view, gview = self._slot(data[m], p), self._slot(grad[m], p)
            view.copy_(p.data)
            p.data = view
            if p.grad is not None:
                gview.copy_(p.grad)
            p.grad = gview
        self._homed = tuple((p, p.grad, p.data_ptr()) for p in self.params)  # type: ignore[misc]


class FlatParameters:
    """Parameters re-homed into one contiguous buffer (`flat`), gradients into `flat.grad`;
    the members of each `ParameterBlock` first, as zero-padded stacks."""

    def __init__(self, params: Iterable[nn.Parameter], blocks: Sequence[ParameterBlock] = ()) -> None:
        unique: dict[int, nn.Parameter] = {}
        for p in params:
            unique.setdefault(id(p), p)
        self.params = list(unique.values())
        if not self.params:
            raise ValueError("FlatParameters needs at least one parameter")
        first = self.params[0]
        if any(p.dtype != first.dtype or p.device != first.device for p in self.params):
            raise ValueError("FlatParameters needs parameters of one dtype and device")
        in_block: set[int] = set()
        for b in blocks:
            for t in b.params:
                if id(t) not in unique or id(t) in in_block:
                    raise ValueError("a block's parameters must be among the parameters, each in one block")
                in_block.add(id(t))
        self.blocks = list(blocks)
        sizes = [math.prod(b.shape) for b in self.blocks]
        total = sum(sizes) + sum(p.numel() for p in self.params if id(p) not in in_block)
        # zeros: the blocks' padding must start (and stays) zero
        self.flat = nn.Parameter(torch.zeros(total, dtype=first.dtype, device=first.device))
        self.flat.grad = torch.zeros_like(self.flat)
        self._views: list[tuple[nn.Parameter, Tensor, Tensor]] = []
        offset = 0
        with torch.no_grad():
            for b, n in zip(self.blocks, sizes, strict=True):
                shape = b.storage_shape
                b._home(self.flat.data[offset:offset + n].view(shape), self.flat.grad[offset:offset + n].view(shape))
                self._views += [(unique[id(t)], t.data, t.grad) for t in b.params]  # type: ignore[misc]
                offset += n
            for p in self.params:
                if id(p) in in_block:
                    continue
                n = p.numel()
                if not _dense(p):
                    raise ValueError("FlatParameters needs dense parameters (contiguous in some dimension order)")
                # the same strides as the parameter's: a channels_last convolution weight stays channels_last
                data = self.flat.data[offset:offset + n].as_strided(p.shape, p.stride())
                data.copy_(p.data)
                p.data = data
                grad = self.flat.grad[offset:offset + n].as_strided(p.shape, p.stride())
                if p.grad is not None:
                    grad.copy_(p.grad)
                p.grad = grad
                self._views.append((p, data, grad))
                offset += n

    def zero_grad(self) -> None:
        """Zero every gradient at once (and re-link any that was set to `None` or replaced)."""
        assert self.flat.grad is not None
        self.flat.grad.zero_()
        for p, _, grad in self._views:
            if p.grad is not grad:
                p.grad = grad

    def linked(self) -> bool:
        """Whether every parameter still lives in the buffer (a `p.data = ...` elsewhere breaks it)."""
        return all(p.data.data_ptr() == d.data_ptr() and p.grad is g for p, d, g in self._views)

    def adam(self, lr: float, weight_decay: float = 0.0, betas: tuple[float, float] = (0.9, 0.999)) -> torch.optim.Adam:
        """Adam over the one buffer (the fused kernel where the device has one)."""
        return torch.optim.Adam([self.flat], lr=lr, weight_decay=weight_decay, betas=betas, fused=True)
