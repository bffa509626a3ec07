"""Shape rules of layer kinds, used by shape inference (no torch here).

One rule per layer kind name: `rule(params, shape, ctx) -> shape`. Shapes are
tuples: `(n,)` for a flat vector, `(H, W, C)` for an image or feature map
(channels last, as cameras deliver them). A rule raises `ShapeMismatch`
saying what it found and what it expected. The torch implementations of the
same kinds are in `compodsl.lower.layers`; a test checks both registries cover
every registered layer kind.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

Shape = tuple[int, ...]


class ShapeMismatch(Exception):
    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint


class ShapeContext(Protocol):
    def named(self, name: str) -> Shape: ...

    def action_size(self) -> int: ...

    def slot_output(self, attention: str) -> tuple[int, int]: ...


Rule = Callable[[Any, Shape, ShapeContext], Shape]
RULES: dict[str, Rule] = {}


def shape_rule(*names: str) -> Callable[[Rule], Rule]:
    def wrap(fn: Rule) -> Rule:
        for n in names:
            RULES[n] = fn
        return fn

    return wrap


def fmt(shape: Shape) -> str:
    return "x".join(str(s) for s in shape) if len(shape) > 1 else f"width {shape[0]}"


def _a(shape: Shape) -> str:
    return f"a {fmt(shape)} map" if len(shape) == 3 else f"a vector of {fmt(shape)}"


def flat(shape: Shape, layer: str) -> int:
    if len(shape) != 1:
        raise ShapeMismatch(f"`{layer}` needs a flat vector, found a {fmt(shape)} feature map",
                            "reduce the map first with `spatial_softmax`, `mean_pool` or `flatten`")
    return shape[0]


def spatial(shape: Shape, layer: str) -> tuple[int, int, int]:
    if len(shape) != 3:
        raise ShapeMismatch(f"`{layer}` needs an image or feature map (HxWxC), found a vector of width {shape[0]}",
                            "feed it an image observation such as `obs.image`")
    return shape[0], shape[1], shape[2]


def _get(p: Any, name: str, default: Any) -> Any:
    return getattr(p, name, default) if p is not None else default


def conv_out(h: int, w: int, kernel: tuple[int, int], stride: int, padding: int) -> tuple[int, int]:
    """Output size of a convolution with zero padding `padding` on each side."""
    h2 = (h + 2 * padding - kernel[0]) // stride + 1
    w2 = (w + 2 * padding - kernel[1]) // stride + 1
    if h2 <= 0 or w2 <= 0:
        raise ShapeMismatch(f"a {kernel[0]}x{kernel[1]} kernel does not fit a {h}x{w} map",
                            "use a smaller kernel, a smaller stride or `padding = 1`")
    return h2, w2


@shape_rule("dense")
def _dense(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    flat(s, "dense")
    return (int(p.units),)


@shape_rule("bottleneck")
def _bottleneck(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    flat(s, "bottleneck")
    return (int(p.units),)


@shape_rule("conv")
def _conv(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    h, w, _ = spatial(s, "conv")
    k = tuple(_get(p, "kernel", (3, 3)))
    h2, w2 = conv_out(h, w, (int(k[0]), int(k[1])), int(_get(p, "stride", 1)), int(_get(p, "padding", 0)))
    return (h2, w2, int(p.channels))


ACTIVATIONS = ("relu", "tanh", "elu")


@shape_rule(*ACTIVATIONS, "dropout", "normalize", "spatial_map")
def _same(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    return s


@shape_rule("spatial_softmax")
def _spatial_softmax(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    _, _, c = spatial(s, "spatial_softmax")
    return (2 * c,)


@shape_rule("mean_pool")
def _mean_pool(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    _, _, c = spatial(s, "mean_pool")
    return (c,)


@shape_rule("flatten")
def _flatten(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    return (math.prod(s),)


def other_name(p: Any) -> str:
    o = _get(p, "other", None)
    return str(getattr(o, "text", None) or getattr(o, "target", None) or o)


@shape_rule("concat")
def _concat(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    o = ctx.named(other_name(p))
    if len(s) == 1 and len(o) == 1:
        return (s[0] + o[0],)
    if len(s) == 3 and len(o) == 3 and s[:2] == o[:2]:
        return (s[0], s[1], s[2] + o[2])
    raise ShapeMismatch(f"`concat {other_name(p)}`: the features so far are {_a(s)} but `{other_name(p)}` is {_a(o)}",
                        "concat joins two vectors, or two maps of the same height and width")


@shape_rule("stack")
def _stack(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    o = ctx.named(other_name(p))
    spatial(s, "stack")
    if len(o) != 3 or o[:2] != s[:2]:
        raise ShapeMismatch(f"`stack {other_name(p)}`: the map so far is {_a(s)} but `{other_name(p)}` is {_a(o)}",
                            "stack joins the channels of two images of the same height and width")
    return (s[0], s[1], s[2] + o[2])


@shape_rule("max_pool")
def _max_pool(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    h, w, c = spatial(s, "max_pool")
    kh, kw = (int(x) for x in _get(p, "kernel", (2, 2)))
    if h < kh or w < kw:
        raise ShapeMismatch(f"a {kh}x{kw} pool does not fit a {h}x{w} map", "pool less or earlier")
    return (h // kh, w // kw, c)


@shape_rule("resnet_block")
def _resnet_block(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    h, w, _ = spatial(s, "resnet_block")
    stride = int(_get(p, "stride", 1))
    return (math.ceil(h / stride), math.ceil(w / stride), int(p.channels))


def resnet_v2_plan(stages: int, width: float) -> list[tuple[int, int, int]]:
    """(blocks, bottleneck width, output channels) of the first `stages` stages of ResNet-50 v2."""
    blocks = (3, 4, 6, 3)
    return [(blocks[i], max(1, int(64 * 2**i * width)), max(4, int(256 * 2**i * width))) for i in range(stages)]


@shape_rule("resnet_v2")
def _resnet_v2(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    # stem: 7x7 stride-2 conv and 3x3 stride-2 max pool; stages after the first halve the map.
    h, w, _ = spatial(s, "resnet_v2")
    plan = resnet_v2_plan(int(p.stages), float(p.width))
    h, w = math.ceil(h / 4), math.ceil(w / 4)
    for _ in plan[1:]:
        h, w = math.ceil(h / 2), math.ceil(w / 2)
    return (h, w, plan[-1][2])


@shape_rule("attention_slots")
def _attention_slots(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    flat(s, "attention_slots")
    k, per_slot = ctx.slot_output(str(p.attention))
    return (s[0] + k * per_slot,)


@shape_rule("object_pointer")
def _object_pointer(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    flat(s, "object_pointer")
    return (2 * int(p.coords),)


@shape_rule("action")
def _action(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    flat(s, "action")
    return (ctx.action_size(),)


@shape_rule("gaussian")
def _gaussian(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    flat(s, "gaussian")
    return (ctx.action_size(),)


@shape_rule("categorical")
def _categorical(p: Any, s: Shape, ctx: ShapeContext) -> Shape:
    flat(s, "categorical")
    return (int(p.n),)


@dataclass(frozen=True)
class FixedContext:
    """A context with fixed names and action size, for tests and typing."""

    names: dict[str, Shape]
    actions: int | None = None

    def named(self, name: str) -> Shape:
        if name not in self.names:
            raise ShapeMismatch(f"`{name}` is not an input of this pipeline",
                                "inputs: " + ", ".join(self.names) if self.names else None)
        return self.names[name]

    def action_size(self) -> int:
        if self.actions is None:
            raise ShapeMismatch("`action` has no robot to size it", "use `action` only in a robot module")
        return self.actions

    def slot_output(self, attention: str) -> tuple[int, int]:
        return (1, 4)
