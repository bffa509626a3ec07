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
"""

from __future__ import annotations

from collections.abc import Iterable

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


class FlatParameters:
    """Parameters re-homed into one contiguous buffer (`flat`), gradients into `flat.grad`."""

    def __init__(self, params: Iterable[nn.Parameter]) -> None:
        unique: dict[int, nn.Parameter] = {}
        for p in params:
            unique.setdefault(id(p), p)
        self.params = list(unique.values())
        if not self.params:
            raise ValueError("FlatParameters needs at least one parameter")
        first = self.params[0]
        if any(p.dtype != first.dtype or p.device != first.device for p in self.params):
            raise ValueError("FlatParameters needs parameters of one dtype and device")
        total = sum(p.numel() for p in self.params)
        self.flat = nn.Parameter(torch.empty(total, dtype=first.dtype, device=first.device))
        self.flat.grad = torch.zeros_like(self.flat)
        self._views: list[tuple[nn.Parameter, Tensor, Tensor]] = []
        offset = 0
        with torch.no_grad():
            for p in self.params:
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
