"""Torch implementations of the layer kinds, registered by name.

`@layer_impl("dense")` attaches a builder `(params, in_shape, out_shape, ctx)
-> nn.Module` to the layer kind of that name (schemas are in
`compodsl.vocabulary.layers`, shape rules in `compodsl.passes.layer_shapes`).
Every layer module takes `(x, env)`: `x` the running tensor, `env` the
module's named inputs (for `concat` and `stack`). Flat tensors are (B, n);
feature maps are NCHW inside a module, while shapes at compile time read HxWxC
as cameras deliver them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from compodsl.passes.layer_shapes import ACTIVATIONS, Shape, other_name, resnet_v2_plan
from compodsl.spans import Span


@dataclass(frozen=True)
class BuildContext:
    names: dict[str, Shape]  # the module's named inputs and their compile-time shapes
    span: Span | None
    slots: dict[str, tuple[int, int]]  # attention name -> (K slots, numbers per slot position)


Builder = Callable[[Any, Shape, Shape, BuildContext], "Layer"]
IMPLS: dict[str, Builder] = {}


def layer_impl(*names: str) -> Callable[[Builder], Builder]:
    def wrap(fn: Builder) -> Builder:
        for n in names:
            IMPLS[n] = fn
        return fn

    return wrap


class Layer(nn.Module):
    """Base of every lowered layer: `forward(x, env)`, with the spec span it came from."""

    span: Span | None = None

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError


class Apply(Layer):
    """A layer that only transforms `x` with a torch module."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return self.inner(x)  # type: ignore[no-any-return]


def _get(p: Any, name: str, default: Any) -> Any:
    return getattr(p, name, default) if p is not None else default


@layer_impl("dense")
def _dense(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Apply(nn.Linear(s[0], out[0]))


@layer_impl("action")
def _action(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Apply(nn.Linear(s[0], out[0]))


class Bottleneck(Layer):
    """Linear to a narrow width, ReLU, dropout: the module interface of §3.3.4
    (§3.4.3: "12-unit bottleneck, ReLU, dropout keep 0.8")."""

    def __init__(self, n_in: int, n_out: int, dropout: float) -> None:
        super().__init__()
        self.linear = nn.Linear(n_in, n_out)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return self.dropout(F.relu(self.linear(x)))  # type: ignore[no-any-return]


@layer_impl("bottleneck")
def _bottleneck(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Bottleneck(s[0], out[0], float(p.dropout))


@layer_impl("conv")
def _conv(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Apply(nn.Conv2d(s[2], out[2], tuple(p.kernel), stride=p.stride, padding=p.padding))


_ACT: dict[str, Callable[[], nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


def _activation(cls: Callable[[], nn.Module]) -> Builder:
    return lambda p, s, out, ctx: Apply(cls())


for _name in ACTIVATIONS:
    layer_impl(_name)(_activation(_ACT[_name]))


@layer_impl("dropout")
def _dropout(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Apply(nn.Dropout(float(p.p)))


class Normalize(Layer):
    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return F.normalize(x, dim=-1)


@layer_impl("normalize")
def _normalize(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Normalize()


class SpatialMap(Layer):
    """Marks the map that `<embedding>.spatial(x)` returns; identity otherwise."""

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return x


@layer_impl("spatial_map")
def _spatial_map(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return SpatialMap()


class _SpatialSoftmax(torch.autograd.Function):
    """Feature points of a (B, C, H, W) map of any layout and dtype, computed in
    float32 on a (B, C, H*W) copy, with the gradient handed back in the input's
    layout and dtype.

    Why by hand: the softmax runs over the pixels, which in the convolutions'
    channels_last layout are the strided dimension, and PyTorch's strided
    softmax is slow, badly so in bfloat16 (the image bank's training precision
    on CPUs with native bf16): there the spatial softmax took 44% of a
    reach_colors training step, more than the convolutions. One transposing
    copy to float32 makes it a contiguous last-dimension softmax; the
    expectation is one matrix product with the pixel grid. The backward is
    softmax's, `p * (g_p - g . E[position])` with `g_p = g @ grid^T` (the
    dot product needs no reduction over the pixels), written back in one copy
    to the input's layout, so the ReLU and convolution backward passes stay on
    their channels_last path. docs/results/chapter3.md has the measurements."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, grid: Tensor) -> Tensor:
        b, c, h, w = x.shape
        work = torch.float64 if x.dtype == torch.float64 else torch.float32
        direct = x.dtype == work and x.is_contiguous()
        if direct:
            v = x.view(b, c, h * w)
        else:
            v = torch.empty((b, c, h * w), dtype=work, device=x.device)
            v.view(b, c, h, w).copy_(x)  # one pass: any layout, to float32
        with torch.autocast(x.device.type, enabled=False):  # mm would run in bf16 under autocast
            p = torch.softmax(v, dim=-1)
            points = torch.mm(p.view(b * c, h * w), grid.to(work)).view(b, c, 2)
        ctx.save_for_backward(p, grid, points)
        channels_last = not direct and x.is_contiguous(memory_format=torch.channels_last)
        ctx.like = (x.shape, x.dtype, torch.channels_last if channels_last else torch.contiguous_format, direct)
        return points.transpose(1, 2).reshape(b, 2 * c)  # all x, then all y

    @staticmethod
    def backward(ctx: Any, *grads: Tensor) -> tuple[Tensor, None]:
        p, grid, points = ctx.saved_tensors
        (b, c, h, w), dtype, layout, direct = ctx.like
        g = grads[0].to(p.dtype).view(b, 2, c).transpose(1, 2)  # (B, C, 2)
        dot = (g * points).sum(-1, keepdim=True)  # g . E[position] = sum over pixels of p * g_p
        gv = torch.mm(g.reshape(b * c, 2), grid.to(p.dtype).t()).view(b, c, h * w).sub_(dot).mul_(p)
        if direct:
            return gv.view(b, c, h, w), None
        gx = torch.empty((b, c, h, w), dtype=dtype, device=p.device, memory_format=layout)  # the input's layout
        gx.copy_(gv.view(b, c, h, w))
        return gx, None


class SpatialSoftmax(Layer):
    """Feature points: each channel's expected image position under a softmax
    over its activations (§3.4.3). Output [x_1..x_C, y_1..y_C] in [-1, 1], in
    float32 (`_SpatialSoftmax`)."""

    def __init__(self, h: int, w: int) -> None:
        super().__init__()
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        self.grid: Tensor  # (H*W, 2): each pixel's (x, y)
        self.register_buffer("grid", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1), persistent=False)

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        out: Tensor = _SpatialSoftmax.apply(x, self.grid)
        return out


@layer_impl("spatial_softmax")
def _spatial_softmax(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return SpatialSoftmax(s[0], s[1])


class MeanPool(Layer):
    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return x.mean(dim=(2, 3))


@layer_impl("mean_pool")
def _mean_pool(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return MeanPool()


@layer_impl("max_pool")
def _max_pool(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Apply(nn.MaxPool2d(tuple(p.kernel)))


class Flatten(Layer):
    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return x.flatten(1)


@layer_impl("flatten")
def _flatten(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Flatten()


class Join(Layer):
    """`concat x` / `stack x`: join the running tensor with a named input
    (last dim for vectors, channels for maps)."""

    def __init__(self, other: str, spatial: bool) -> None:
        super().__init__()
        self.other = other
        self.dim = 1 if spatial else -1

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return torch.cat([x, env[self.other]], dim=self.dim)


@layer_impl("concat", "stack")
def _join(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Join(other_name(p), len(s) == 3)


class ResnetBlock(Layer):
    """A pre-activation (v2) bottleneck residual block: 1x1 -> 3x3 (stride) ->
    1x1 to `c_out` channels, bottleneck width c_out / 4. No batch norm, so a
    sample's output does not depend on the rest of its batch (grouped
    execution equals the per-world loop)."""

    def __init__(self, c_in: int, c_out: int, stride: int, width: int | None = None) -> None:
        super().__init__()
        mid = width or max(1, c_out // 4)
        self.a = nn.Conv2d(c_in, mid, 1)
        self.b = nn.Conv2d(mid, mid, 3, stride=stride, padding=1)
        self.c = nn.Conv2d(mid, c_out, 1)
        self.skip = nn.Conv2d(c_in, c_out, 1, stride=stride) if (c_in != c_out or stride != 1) else None

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        pre = F.relu(x)
        y = self.c(F.relu(self.b(F.relu(self.a(pre)))))
        return (self.skip(pre) if self.skip is not None else x) + y


@layer_impl("resnet_block")
def _resnet_block(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return ResnetBlock(s[2], out[2], int(p.stride))


class ResnetV2(Layer):
    """The first stages of ResNet-50 v2 (§5.3): a 7x7 stride-2 stem, a 3x3
    stride-2 max pool, then bottleneck blocks per stage (3, 4, 6, 3)."""

    def __init__(self, c_in: int, stages: int, width: float) -> None:
        super().__init__()
        plan = resnet_v2_plan(stages, width)
        stem = max(4, int(64 * width))
        self.stem = nn.Conv2d(c_in, stem, 7, stride=2, padding=3)
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)
        blocks: list[nn.Module] = []
        c = stem
        for i, (n, mid, c_out) in enumerate(plan):
            for j in range(n):
                blocks.append(ResnetBlock(c, c_out, 2 if (i > 0 and j == 0) else 1, mid))
                c = c_out
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        x = self.pool(self.stem(x))
        for b in self.blocks:
            x = b(x, env)
        return x


@layer_impl("resnet_v2")
def _resnet_v2(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return ResnetV2(s[2], int(p.stages), float(p.width))


class GaussianHead(Layer):
    """Mean of a diagonal Gaussian over actions; `log_std` a learned vector
    starting at log(init_std) (state independent)."""

    def __init__(self, n_in: int, n_out: int, init_std: float) -> None:
        super().__init__()
        self.mean = nn.Linear(n_in, n_out)
        self.log_std = nn.Parameter(torch.full((n_out,), math.log(init_std)))

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return self.mean(x)  # type: ignore[no-any-return]


@layer_impl("gaussian")
def _gaussian(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return GaussianHead(s[0], out[0], float(p.init_std))


@layer_impl("categorical")
def _categorical(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Apply(nn.Linear(s[0], out[0]))  # logits; the loss or sampler applies the softmax


class AttentionSlots(Layer):
    """K task-specific slots W in R^{K x D} over N proposals (§4.3); their
    positions are concatenated to the features.

    The proposals arrive as the module input named after the attention
    declaration, (B, N, D + 4): a feature f(o_i) of width D and a box g(o_i) =
    (x0, y0, x1, y1). p(o_i|w_j) = softmax_i(w_j . f(o_i) / |f(o_i)|); W is not
    normalised (it sets the peakiness). Training: the soft position
    nu_j = sum_i g(o_i) p(o_i|w_j); evaluation: the argmax proposal's box.
    The last probabilities are kept for the entropy regulariser.
    """

    def __init__(self, attention: str, slots: int, width: int, per_slot: int) -> None:
        super().__init__()
        self.attention = attention
        self.weight = nn.Parameter(torch.randn(slots, width) * 0.1)
        self.width = width
        self.per_slot = per_slot
        self.last_probs: Tensor | None = None

    def probs(self, proposals: Tensor) -> Tensor:
        f = proposals[..., : self.width]
        f = f / f.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        return torch.softmax(torch.einsum("bnd,kd->bkn", f, self.weight), dim=-1)  # (B, K, N)

    def positions(self, proposals: Tensor) -> Tensor:
        p = self.probs(proposals)
        box = proposals[..., self.width:self.width + 4]
        if self.per_slot == 2:
            box = torch.stack([(box[..., 0] + box[..., 2]) / 2, (box[..., 1] + box[..., 3]) / 2], dim=-1)
        if self.training:
            self.last_probs = p
            pos = torch.einsum("bkn,bnc->bkc", p, box)
        else:
            idx = p.argmax(dim=-1)  # (B, K)
            pos = torch.gather(box, 1, idx.unsqueeze(-1).expand(-1, -1, box.shape[-1]))
        return pos.flatten(1)

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return torch.cat([x, self.positions(env[self.attention])], dim=-1)


@layer_impl("attention_slots")
def _attention_slots(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    name = str(p.attention)
    n, d4 = ctx.names[name]  # proposals (N, D + 4), added as an input by shape inference
    k, per_slot = ctx.slots[name]
    return AttentionSlots(name, k, d4 - 4, per_slot)


class ObjectPointer(Layer):
    """Object-centric pick and place (§6.4.2): a softmax over `objects`
    positions picks the grasp point (weighted average in training, argmax at
    test); a dense layer on the features and weights gives the place point."""

    def __init__(self, n_in: int, objects: int, coords: int) -> None:
        super().__init__()
        self.objects = objects
        self.coords = coords
        self.logits = nn.Linear(n_in, objects)
        self.place = nn.Linear(n_in + objects, coords)

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        w = torch.softmax(self.logits(x), dim=-1)
        pos = x[..., : 3 * self.objects].reshape(x.shape[0], self.objects, 3)[..., : self.coords]
        if self.training:
            grasp = torch.einsum("bo,boc->bc", w, pos)
        else:
            grasp = torch.gather(pos, 1, w.argmax(-1)[:, None, None].expand(-1, 1, self.coords))[:, 0]
        return torch.cat([grasp, self.place(torch.cat([x, w], dim=-1))], dim=-1)


@layer_impl("object_pointer")
def _object_pointer(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return ObjectPointer(s[0], int(p.objects), int(p.coords))


def build_layer(name: str, params: Any, in_shape: Shape, out_shape: Shape, ctx: BuildContext,
                span: Span | None) -> Layer:
    layer = IMPLS[name](params, in_shape, out_shape, ctx)
    layer.span = span
    return layer
