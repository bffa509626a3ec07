"""Batched execution of a module family: every member in one call per layer.

The members of a family share one pipeline; they differ in their weights and,
where a robot DoV sets observation or action widths, in the widths of some
inputs and of the output. At the batch sizes of multi-world training (tens
of samples per world) a member's call costs mostly per-operation overhead, so
running M members as M calls costs about M times one call. `BatchedFamily`
runs them as one: inputs laid out as (members, rows, width), each linear
layer one `baddbmm` over the members' weights stacked for the step, each
activation one call.

Members that differ in width are zero-padded to the widest: a padded input
column meets a zero weight column, a padded output unit has a zero weight row
and zero bias, so it stays zero through the activations below (all map 0 to
0) and every real row's output and every gradient equal the per-member call
(up to the order of float summation). Padded rows (a member serving fewer
samples than the busiest) compute values nobody reads.

Where the members' weights live in `ParameterBlock`s of the optimiser's
buffer (`FlatParameters(..., blocks=family.blocks())`), a layer reads the
stack as one view instead of stacking and padding it, and its backward
accumulates the weights' gradient into the gradient block in one call
(`_BlockLinear`): about 150 fewer small operations per step for the two
families of reach_positions (docs/compiler.md). A resident family whose ops
all have a hand-written backward (linear, ReLU, tanh, dropout, joins) runs as
one autograd node (`_Chain`) instead of one per layer.

Supported layers: dense / action (linear), bottleneck, relu / tanh / elu,
dropout, normalize, and concat of vectors. A family with any other layer
(convolutions, attention, spatial maps), or whose padding would cost more
than `MAX_WASTE` times the real work, runs by gather/scatter instead
(`compodsl.lower.grouped`), and so does a family whose members serve more
than `MAX_ROWS` samples each: there a member's call is compute-bound, and
one matrix product per member beats the batched product and its padding.
docs/compiler.md has the measurements.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from compodsl.lower.bank import BankModule
from compodsl.lower.flat import ParameterBlock
from compodsl.lower.layers import Apply, Bottleneck, Join, Normalize

MAX_WASTE = 1.5  # padded work over real work above which a family runs by gather/scatter
MAX_ROWS = 128  # rows per member above which a member's call is compute-bound and one mm each is faster
_ZERO_PRESERVING = (nn.ReLU, nn.Tanh, nn.ELU, nn.Dropout)

Layout = tuple[tuple[tuple[int, ...], int], ...]  # segments: (width per member, padded width)


@dataclass(frozen=True)
class _Linear:
    layers: tuple[nn.Linear, ...]  # one per member
    layout: Layout  # the input's column segments
    out: tuple[int, ...]  # output width per member
    out_max: int

    @property
    def in_max(self) -> int:
        return sum(pad for _, pad in self.layout)

    def blocks(self) -> tuple[ParameterBlock, ParameterBlock] | None:
        """Weight and bias blocks, where each member's weight is the leading
        slice of the padded one and stays dense in the buffer: every column
        segment but the last is equally wide in all members (the padding is on
        the right), members narrower in columns agree in rows (the block is then
        stored transposed), and all have biases."""
        if any(lin.bias is None for lin in self.layers):
            return None
        if any(len(set(widths)) != 1 for widths, _ in self.layout[:-1]):
            return None
        narrow_cols = len(set(self.layout[-1][0])) != 1
        if narrow_cols and len(set(self.out)) != 1:
            return None  # padded in both dimensions: no dense slot
        m = len(self.layers)
        return (ParameterBlock(tuple(lin.weight for lin in self.layers), (m, self.out_max, self.in_max),
                               transposed=narrow_cols),
                ParameterBlock(tuple(lin.bias for lin in self.layers), (m, self.out_max)))

    def padded(self) -> bool:
        return (any(d != pad for widths, pad in self.layout for d in widths)
                or any(o != self.out_max for o in self.out))

    def stacked(self) -> tuple[Tensor, Tensor]:
        """The members' weights (M, out, in) and biases (M, 1, out), zero-padded, for this step."""
        if not self.padded():
            ws = torch.stack([lin.weight for lin in self.layers])
            bs = torch.stack([_bias(lin) for lin in self.layers])
            return ws, bs.unsqueeze(1)
        weights, biases = [], []
        for m, lin in enumerate(self.layers):
            w, b = lin.weight, _bias(lin)
            cols = [(widths[m], pad) for widths, pad in self.layout]
            if all(d == pad for d, pad in cols[:-1]):  # only the last segment is narrow: one pad
                w = F.pad(w, (0, cols[-1][1] - cols[-1][0], 0, self.out_max - w.shape[0]))
            else:
                parts, at = [], 0
                for d, pad in cols:
                    parts.append(w[:, at:at + d])
                    if pad > d:
                        parts.append(w.new_zeros(w.shape[0], pad - d))
                    at += d
                w = F.pad(torch.cat(parts, dim=1), (0, 0, 0, self.out_max - w.shape[0]))
            weights.append(w)
            biases.append(F.pad(b, (0, self.out_max - b.shape[0])))
        return torch.stack(weights), torch.stack(biases).unsqueeze(1)

    def work(self) -> tuple[int, int]:
        """(real, padded) multiply-adds per row of every member together."""
        real = sum(lin.in_features * lin.out_features for lin in self.layers)
        return real, len(self.layers) * self.in_max * self.out_max


def _bias(lin: nn.Linear) -> Tensor:
    return lin.bias if lin.bias is not None else lin.weight.new_zeros(lin.out_features)


def _accumulate_grads(wb: ParameterBlock, bb: ParameterBlock, h: Tensor, g: Tensor) -> None:
    """Add a resident layer's weight and bias gradients, for input `h` and output
    gradient `g` (M, R, out), straight into the gradient blocks: the members'
    `.grad`s, in float32 (under autocast the product ran in bf16)."""
    assert wb.grad is not None and bb.grad is not None
    dtype = wb.grad.dtype
    g = g if g.dtype == dtype else g.to(dtype)
    h = h if h.dtype == dtype else h.to(dtype)
    if wb.transposed:
        wb.grad.baddbmm_(h.transpose(1, 2), g)
    else:
        wb.grad.baddbmm_(g.transpose(1, 2), h)
    bb.grad.add_(g.sum(1))


class _BlockLinear(torch.autograd.Function):
    """One batched linear layer over resident weight and bias blocks, and the
    ReLU after it where there is one.

    Forward: `b + h @ w^T` per member (then ReLU, in place). Backward: the
    input's gradient as autograd would compute it, and the weights' and
    biases' gradients added straight into the gradient blocks (`baddbmm_`,
    `add_`), which are the members' `.grad`s, instead of returned to autograd,
    which would hand each member its slice through one accumulation per tensor. One member
    parameter that requires a gradient (`anchor`) is passed only so that
    autograd runs this backward when the input does not require one; it gets
    `None` back. (Passing every member parameter cost 80 µs a step, under
    cProfile, in `Function.apply`'s handling of its arguments.)"""

    @staticmethod
    def forward(ctx: Any, h: Tensor, relu: bool, wb: ParameterBlock, bb: ParameterBlock, anchor: Tensor) -> Tensor:
        assert wb.data is not None and bb.data is not None
        wt = wb.data if wb.transposed else wb.data.transpose(1, 2)  # (M, in, out)
        y = torch.baddbmm(bb.data.unsqueeze(1), h, wt)
        if relu:
            y.clamp_min_(0.0)
        ctx.save_for_backward(h, wt, y if relu else None)
        ctx.blocks = (wb, bb)
        return y

    @staticmethod
    def backward(ctx: Any, *grads: Tensor) -> tuple[Tensor | None, ...]:
        (g,) = grads
        h, wt, y = ctx.saved_tensors
        wb, bb = ctx.blocks
        if y is not None:
            g = torch.ops.aten.threshold_backward(g, y, 0.0)
        if ctx.needs_input_grad[4]:
            _accumulate_grads(wb, bb, h, g)
        gh = torch.bmm(g, wt.transpose(1, 2).to(g.dtype)) if ctx.needs_input_grad[0] else None
        return (gh, *([None] * (len(ctx.needs_input_grad) - 1)))


class _Chain(torch.autograd.Function):
    """A resident family's whole pipeline as one autograd node: the layers of
    `_BlockLinear` (and ReLU, tanh, dropout and joins between them) run in one
    forward, and one backward walks them in reverse by hand. Six `_BlockLinear`
    nodes cost reach_positions about 0.1 ms a step in `Function.apply` and the
    engine's calls into Python (docs/compiler.md); the arithmetic is the same
    op for op. The weights' gradients go straight into the gradient blocks, as
    in `_BlockLinear`; `anchor` makes autograd call the backward when no input
    needs a gradient."""

    @staticmethod
    def forward(ctx: Any, family: BatchedFamily, counts: Sequence[int] | None, anchor: Tensor,
                *inputs: Tensor) -> Tensor:
        assert family.chain is not None
        tape: list[tuple[Any, ...]] = []  # per op, what its backward needs
        saved: list[Tensor] = []
        h = inputs[0]
        width = h.shape[-1]  # of the running activation (a join's split point)
        for step in family.chain:
            kind = step[0]
            if kind == "linear":
                _, wb, bb, relu = step
                wt, bias = family._views(wb, bb)
                y = torch.baddbmm(bias, h, wt)
                if relu:
                    y.clamp_min_(0.0)
                tape.append(("linear", wb, bb, relu, len(saved)))
                saved += [h, wt, y]
                h = y
            elif kind == "relu":
                h = torch.relu(h)
                tape.append(("relu", len(saved)))
                saved.append(h)
            elif kind == "tanh":
                h = torch.tanh(h)
                tape.append(("tanh", len(saved)))
                saved.append(h)
            elif kind == "dropout":
                mask = family._dropout_mask(h, step[1], counts, family._drop_widths[step[2]])
                if mask is None:
                    continue
                h = h * mask
                tape.append(("dropout", len(saved)))
                saved.append(mask)
            else:  # join
                j = step[1]
                tape.append(("join", j, width))
                h = torch.cat([h, inputs[j]], dim=-1)
            width = h.shape[-1]
        ctx.save_for_backward(*saved)
        ctx.tape = tape
        ctx.n_inputs = len(inputs)
        return h

    @staticmethod
    def backward(ctx: Any, *grads: Tensor) -> tuple[Tensor | None, ...]:
        (g,) = grads
        saved = ctx.saved_tensors
        needs = ctx.needs_input_grad  # (family, counts, anchor, *inputs)
        train = needs[2]
        # need_below[k]: whether anything under op k (its input's chain) needs a gradient
        need_below, need = [], needs[3]
        for entry in ctx.tape:
            need_below.append(need)
            need = need or (entry[0] == "linear" and train) or (entry[0] == "join" and needs[3 + entry[1]])
        input_grads: list[Tensor | None] = [None] * ctx.n_inputs

        def add(j: int, grad: Tensor) -> None:
            old = input_grads[j]
            input_grads[j] = grad if old is None else old + grad

        for k in range(len(ctx.tape) - 1, -1, -1):
            entry = ctx.tape[k]
            kind = entry[0]
            if kind == "linear":
                _, wb, bb, relu, at = entry
                h, wt, y = saved[at:at + 3]
                if relu:
                    g = torch.ops.aten.threshold_backward(g, y, 0.0)
                if train:
                    _accumulate_grads(wb, bb, h, g)
            elif kind == "join" and needs[3 + entry[1]]:  # the columns after the split are input j's
                add(entry[1], g[..., entry[2]:])
            if not need_below[k]:
                break
            if kind == "linear":
                g = torch.bmm(g, (wb.data if not wb.transposed else wt.transpose(1, 2)).to(g.dtype))
            elif kind == "relu":
                g = torch.ops.aten.threshold_backward(g, saved[entry[1]], 0.0)
            elif kind == "tanh":
                y = saved[entry[1]]
                g = g * (1 - y * y)
            elif kind == "dropout":
                g = g * saved[entry[1]]
            else:
                g = g[..., :entry[2]]
        else:
            add(0, g)
        return (None, None, None, *input_grads)


Op = _Linear | nn.Module | int | None  # linear, elementwise module, join input index, normalize (None)


class BatchedFamily:
    """A family's members run as one padded batch (built only where every layer allows it)."""

    def __init__(self, members: Sequence[BankModule], ops: list[Op], in_widths: tuple[tuple[int, ...], ...],
                 out: tuple[int, ...]) -> None:
        self.members = list(members)
        self.ops = ops
        self.in_widths = in_widths  # per input: width per member
        self.in_max = tuple(max(w) for w in in_widths)
        self.out = out
        self.out_max = max(out)
        linears = [op for op in ops if isinstance(op, _Linear)]
        real = sum(lin.work()[0] for lin in linears)
        self.column_waste = sum(lin.work()[1] for lin in linears) / max(real, 1)
        self._blocks = {id(op): op.blocks() for op in linears}
        self._all_blocks = [b for pair in self._blocks.values() if pair is not None for b in pair]
        self.chain = self._chain()
        self._view_cache: dict[int, tuple[Tensor, Tensor, Tensor, Tensor]] = {}
        # each dropout's input: the members' real widths where they are its leading columns
        self._drop_widths: dict[int, tuple[int, ...] | None] = {}
        widths: tuple[int, ...] | None = in_widths[0]
        for k, op in enumerate(ops):
            if isinstance(op, _Linear):
                widths = op.out
            elif isinstance(op, int):  # joined columns stay leading only after equally wide ones
                widths = (tuple(a + b for a, b in zip(widths, in_widths[op], strict=True))
                          if widths is not None and len(set(widths)) == 1 else None)
            elif isinstance(op, nn.Dropout):
                self._drop_widths[k] = widths

    def _views(self, wb: ParameterBlock, bb: ParameterBlock) -> tuple[Tensor, Tensor]:
        """A resident layer's weights as (M, in, out) and biases as (M, 1, out): views
        of the blocks, made once per homing of the blocks (a view costs ~1.5 µs a call)."""
        assert wb.data is not None and bb.data is not None
        cached = self._view_cache.get(id(wb))
        if cached is None or cached[0] is not wb.data or cached[1] is not bb.data:
            cached = (wb.data, bb.data, wb.data if wb.transposed else wb.data.transpose(1, 2), bb.data.unsqueeze(1))
            self._view_cache[id(wb)] = cached
        return cached[2], cached[3]

    def _chain(self) -> list[tuple[Any, ...]] | None:
        """The ops as `_Chain` runs them on resident blocks (a linear layer with the
        ReLU after it fused), or None where an op has no hand-written backward there
        (ELU, normalize) or a linear layer has no blocks: the family then runs layer
        by layer."""
        chain: list[tuple[Any, ...]] = []
        k = 0
        while k < len(self.ops):
            op = self.ops[k]
            k += 1
            if isinstance(op, _Linear):
                pair = self._blocks[id(op)]
                if pair is None:
                    return None
                relu = k < len(self.ops) and isinstance(self.ops[k], nn.ReLU)
                k += relu
                chain.append(("linear", *pair, relu))
            elif isinstance(op, int):
                chain.append(("join", op))
            elif isinstance(op, nn.ReLU):
                chain.append(("relu",))
            elif isinstance(op, nn.Tanh):
                chain.append(("tanh",))
            elif isinstance(op, nn.Dropout):
                chain.append(("dropout", op, k - 1))
            else:
                return None
        return chain

    def blocks(self) -> list[ParameterBlock]:
        """The weight and bias blocks this family can run on resident (for `FlatParameters`)."""
        return list(self._all_blocks)

    def resident(self) -> bool:
        """Whether this family has blocks and every one is homed and still linked."""
        return bool(self._all_blocks) and all(b.bound() for b in self._all_blocks)

    @classmethod
    def build(cls, members: Sequence[BankModule]) -> BatchedFamily | None:
        """The batched form of these members, or None where a layer cannot be batched."""
        if len(members) < 2:
            return None
        first = members[0]
        if any(len(s) != 1 for s in first.input_shapes) or len(first.out_shape) != 1:
            return None
        if any(len(m.layers) != len(first.layers) or len(m.input_names) != len(first.input_names)
               for m in members):
            return None
        in_widths = tuple(tuple(int(m.input_shapes[j][0]) for m in members) for j in range(len(first.input_names)))
        layout: Layout = ((in_widths[0], max(in_widths[0])),)
        ops: list[Op] = []
        for k, layer in enumerate(first.layers):
            column = [m.layers[k] for m in members]
            if any(type(x) is not type(layer) for x in column):
                return None
            if isinstance(layer, Join):
                if layer.dim != -1:
                    return None
                j = first.input_names.index(layer.other)
                ops.append(j)
                layout = (*layout, (in_widths[j], max(in_widths[j])))
            elif isinstance(layer, Bottleneck):
                lin = _linear([x.linear for x in column if isinstance(x, Bottleneck)], layout)
                if lin is None:
                    return None
                ops += [lin, nn.ReLU(), layer.dropout]
                layout = ((lin.out, lin.out_max),)
            elif isinstance(layer, Apply) and isinstance(layer.inner, nn.Linear):
                lin = _linear([x.inner for x in column if isinstance(x, Apply) and isinstance(x.inner, nn.Linear)],
                              layout)
                if lin is None:
                    return None
                ops.append(lin)
                layout = ((lin.out, lin.out_max),)
            elif isinstance(layer, Apply) and isinstance(layer.inner, _ZERO_PRESERVING):
                if any(type(x.inner) is not type(layer.inner) for x in column if isinstance(x, Apply)):
                    return None
                if isinstance(layer.inner, nn.Dropout) and any(
                        isinstance(x, Apply) and isinstance(x.inner, nn.Dropout) and x.inner.p != layer.inner.p
                        for x in column):
                    return None
                ops.append(layer.inner)
            elif isinstance(layer, Normalize):
                ops.append(None)
            else:
                return None
        (out, _), = layout
        if len(layout) != 1 or tuple(int(m.out_shape[0]) for m in members) != out:
            return None
        return cls(members, ops, in_widths, out)

    def pays(self, rows: Sequence[int]) -> bool:
        """Whether batching beats one call per member for members serving `rows` samples each:
        small batches (per-call overhead dominates) and little padding (bench/multiworld.py)."""
        waste = self.column_waste * len(rows) * max(rows) / max(sum(rows), 1)
        return max(rows) <= MAX_ROWS and waste <= MAX_WASTE

    def __call__(self, inputs: list[Tensor], counts: Sequence[int] | None = None) -> Tensor:
        """Inputs (M, R, width_j padded), output (M, R, out_max). `counts`: the real
        rows of each member, so that dropout draws what one call per member draws."""
        resident = self.resident()
        if resident and self.chain is not None:
            anchor = next((t for b in self._all_blocks for t in b.params if t.requires_grad), self._all_blocks[0].params[0])
            return _Chain.apply(self, counts, anchor, *inputs)
        h = inputs[0]
        ops, k = self.ops, 0
        while k < len(ops):
            op = ops[k]
            k += 1
            if isinstance(op, _Linear):
                pair = self._blocks[id(op)] if resident else None
                if pair is not None:
                    wb, bb = pair
                    relu = k < len(ops) and isinstance(ops[k], nn.ReLU)  # fused: one autograd node, not two
                    k += relu
                    anchor = next((t for t in (*wb.params, *bb.params) if t.requires_grad), wb.params[0])
                    h = _BlockLinear.apply(h, relu, wb, bb, anchor)
                    continue
                w, b = op.stacked()
                h = torch.baddbmm(b, h, w.transpose(1, 2))
            elif isinstance(op, int):
                h = torch.cat([h, inputs[op]], dim=-1)
            elif op is None:
                h = F.normalize(h, dim=-1)
            elif isinstance(op, nn.Dropout):
                h = self._dropout(h, op, counts, self._drop_widths[k - 1])
            else:
                h = op(h)
        return h

    @staticmethod
    def _dropout(h: Tensor, op: nn.Dropout, counts: Sequence[int] | None, widths: Sequence[int] | None) -> Tensor:
        mask = BatchedFamily._dropout_mask(h, op, counts, widths)
        return h if mask is None else h * mask

    @staticmethod
    def _dropout_mask(h: Tensor, op: nn.Dropout, counts: Sequence[int] | None,
                      widths: Sequence[int] | None) -> Tensor | None:
        """Dropout's mask, scaled (None where dropout is off), as one call per member
        would draw it: the same random numbers, member by member, on each member's
        real rows and columns (`F.dropout` is `x * bernoulli(1 - p) / (1 - p)`). So
        the execution strategy changes how fast training runs, not which samples
        it drops (where a member's real columns are not the leading ones, after a
        join of unequal widths, the mask covers every column: still correct, other
        draws)."""
        if not op.training or op.p == 0.0:
            return None
        keep = 1.0 - op.p
        if keep == 0.0:
            return h.new_zeros(h.shape)
        m, r, c = h.shape
        mask = h.new_zeros(h.shape)
        for k in range(m):
            rows, cols = r if counts is None else counts[k], c if widths is None else widths[k]
            (mask[k] if rows == r and cols == c else mask[k, :rows, :cols]).bernoulli_(keep)  # select: 0.8 µs, slice: 2.2
        return mask.div_(keep)


def _linear(layers: list[nn.Linear], layout: Layout) -> _Linear | None:
    """The members' linear layers on an input of this layout (None if the widths disagree)."""
    if len({len(widths) for widths, _ in layout}) != 1 or len(layers) != len(layout[0][0]):
        return None
    if any(lin.in_features != sum(widths[m] for widths, _ in layout) for m, lin in enumerate(layers)):
        return None
    out = tuple(lin.out_features for lin in layers)
    return _Linear(tuple(layers), layout, out, max(out))
