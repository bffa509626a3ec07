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

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from compodsl.passes.layer_shapes import ACTIVATIONS, Shape, other_name
from compodsl.spans import Span


@dataclass(frozen=True)
class BuildContext:
    names: dict[str, Shape]  # the module's named inputs and their compile-time shapes
    span: Span | None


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


@layer_impl("dense", "linear")
def _dense(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Apply(nn.Linear(s[0], out[0]))


@layer_impl("action")
def _action(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Apply(nn.Linear(s[0], out[0]))


class Bottleneck(Layer):
    """Linear to a narrow width, ReLU, dropout: the module interface of §3.3.4."""

    def __init__(self, n_in: int, n_out: int, dropout: float) -> None:
        super().__init__()
        self.linear = nn.Linear(n_in, n_out)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return self.dropout(F.relu(self.linear(x)))  # type: ignore[no-any-return]


@layer_impl("bottleneck")
def _bottleneck(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Bottleneck(s[0], out[0], float(_get(p, "dropout", 0.0)))


def _padding(kernel: tuple[int, int], padding: str) -> tuple[int, int, int, int]:
    if padding == "valid":
        return (0, 0, 0, 0)
    kh, kw = kernel
    return ((kw - 1) // 2, kw // 2, (kh - 1) // 2, kh // 2)


class Conv(Layer):
    def __init__(self, c_in: int, c_out: int, kernel: tuple[int, int], stride: int, padding: str) -> None:
        super().__init__()
        self.pad = _padding(kernel, padding)
        self.conv = nn.Conv2d(c_in, c_out, kernel, stride=stride)

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        if any(self.pad):
            x = F.pad(x, self.pad)
        return self.conv(x)  # type: ignore[no-any-return]


@layer_impl("conv")
def _conv(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    k = tuple(int(v) for v in _get(p, "kernel", (3, 3)))
    return Conv(s[2], out[2], (k[0], k[1]), int(_get(p, "stride", 1)), str(_get(p, "padding", "same")))


_ACT: dict[str, Callable[[], nn.Module]] = {
    "relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU,
    "softplus": nn.Softplus, "gelu": nn.GELU, "identity": nn.Identity,
}


def _activation(cls: Callable[[], nn.Module]) -> Builder:
    return lambda p, s, out, ctx: Apply(cls())


for _name in ACTIVATIONS:
    if _name in _ACT:
        layer_impl(_name)(_activation(_ACT[_name]))


@layer_impl("layer_norm")
def _layer_norm(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Apply(nn.LayerNorm(s[0]) if len(s) == 1 else nn.GroupNorm(1, s[2]))


@layer_impl("dropout")
def _dropout(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    rate = _get(p, "rate", None)
    rate = _get(p, "p", None) if rate is None else rate
    rate = _get(p, "dropout", 0.5) if rate is None else rate
    return Apply(nn.Dropout(float(rate)))


class SpatialSoftmax(Layer):
    """Feature points: each channel's expected image position under a softmax
    over its activations (Levine et al.; §3.4.3). Output [x_1..x_C, y_1..y_C]."""

    def __init__(self, h: int, w: int) -> None:
        super().__init__()
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        self.xs: Tensor
        self.ys: Tensor
        self.register_buffer("xs", xs.reshape(-1), persistent=False)
        self.register_buffer("ys", ys.reshape(-1), persistent=False)

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        p = torch.softmax(x.flatten(2), dim=-1)  # (B, C, H*W)
        return torch.cat([(p * self.xs).sum(-1), (p * self.ys).sum(-1)], dim=-1)


@layer_impl("spatial_softmax")
def _spatial_softmax(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return SpatialSoftmax(s[0], s[1])


class MeanPool(Layer):
    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return x.mean(dim=(2, 3))


@layer_impl("mean_pool", "global_mean_pool")
def _mean_pool(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return MeanPool()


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
    """Pre-activation residual block(s) (ResNet v2, as Grasp2Vec's encoders), no
    batch norm so a sample's output does not depend on the rest of its batch."""

    def __init__(self, c_in: int, c_out: int, stride: int, blocks: int) -> None:
        super().__init__()
        self.convs = nn.ModuleList()
        self.skips = nn.ModuleList()
        for _ in range(max(1, blocks)):
            self.convs.append(nn.ModuleList([nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1),
                                             nn.Conv2d(c_out, c_out, 3, padding=1)]))
            self.skips.append(nn.Conv2d(c_in, c_out, 1, stride=stride) if (c_in != c_out or stride != 1)
                              else nn.Identity())
            c_in, stride = c_out, 1

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        for pair, skip in zip(self.convs, self.skips, strict=False):
            a, b = pair[0], pair[1]  # type: ignore[index]
            y = b(F.relu(a(F.relu(x))))
            x = skip(x) + y
        return x


@layer_impl("resnet_block", "resnet")
def _resnet(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return ResnetBlock(s[2], out[2], int(_get(p, "stride", 1)), int(_get(p, "blocks", 1)))


class GaussianHead(Layer):
    """Mean of a diagonal Gaussian over actions; `log_std` is a free parameter."""

    def __init__(self, n_in: int, n_out: int) -> None:
        super().__init__()
        self.mean = nn.Linear(n_in, n_out)
        self.log_std = nn.Parameter(torch.zeros(n_out))

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        return self.mean(x)  # type: ignore[no-any-return]


@layer_impl("gaussian")
def _gaussian(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return GaussianHead(s[0], out[0])


@layer_impl("categorical")
def _categorical(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return Apply(nn.Linear(s[0], out[0]))  # logits; the loss or sampler applies the softmax


class AttentionSlot(Layer):
    """K task-specific slots over N proposals (§4.3).

    Input (B, N, D+4): a feature f(o_i) of width D and a box g(o_i) = (x0, y0,
    x1, y1). p(o_i|w_j) = softmax_i(w_j . f(o_i) / |f(o_i)|); W is not
    normalised (it sets the peakiness). Training: the soft position
    sum_i centre(g(o_i)) p(o_i|w_j); evaluation: the centre of the argmax box.
    The last probabilities are kept for the entropy regulariser.
    """

    def __init__(self, slots: int, width: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(slots, width) * 0.1)
        self.width = width
        self.last_probs: Tensor | None = None

    def probs(self, x: Tensor) -> Tensor:
        f = x[..., : self.width]
        f = f / f.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        return torch.softmax(torch.einsum("bnd,kd->bkn", f, self.weight), dim=-1)  # (B, K, N)

    def forward(self, x: Tensor, env: dict[str, Tensor]) -> Tensor:
        p = self.probs(x)
        box = x[..., self.width:self.width + 4]
        centre = torch.stack([(box[..., 0] + box[..., 2]) / 2, (box[..., 1] + box[..., 3]) / 2], dim=-1)
        if self.training:
            self.last_probs = p
            pos = torch.einsum("bkn,bnc->bkc", p, centre)
        else:
            idx = p.argmax(dim=-1)  # (B, K)
            pos = torch.gather(centre, 1, idx.unsqueeze(-1).expand(-1, -1, 2))
        return pos.flatten(1)


@layer_impl("attention_slot", "attention")
def _attention(p: Any, s: Shape, out: Shape, ctx: BuildContext) -> Layer:
    return AttentionSlot(int(_get(p, "slots", 1)), s[1] - 4)


def build_layer(name: str, params: Any, in_shape: Shape, out_shape: Shape, ctx: BuildContext,
                span: Span | None) -> Layer:
    layer = IMPLS[name](params, in_shape, out_shape, ctx)
    layer.span = span
    return layer
