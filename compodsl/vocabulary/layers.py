# mypy: disable-error-code="valid-type"
"""Layer kinds usable in module, architecture and embedding pipelines.

The torch lowering attaches an implementation to each name. A pipeline runs
on its first input; later inputs enter through `concat` / `stack` by name.
Sizes are counts (units, channels); kernels are written `3x3`.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, Field

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Decl, Path, PositiveInt, Probability


def _kernel(v: tuple[int, int]) -> tuple[int, int]:
    if min(v) < 1:
        raise ValueError(f"expected a kernel of at least 1x1, found {v[0]}x{v[1]}")
    return v


Kernel = Annotated[tuple[int, int], AfterValidator(_kernel)]


# ---- linear and convolutional ------------------------------------------------------
@register("layer", "dense", positional=("units",))
class Dense(Params):
    """A fully connected layer with `units` outputs (§3.4.3: 80 units)."""

    units: PositiveInt


@register("layer", "conv", positional=("channels", "kernel"))
class Conv(Params):
    """A 2-d convolution, `channels` filters of `kernel` (rows x cols), with
    `stride` and zero `padding` (§3.4.3: conv 10 3x3 -> conv 20 3x3)."""

    channels: PositiveInt
    kernel: Kernel = (3, 3)
    stride: PositiveInt = 1
    padding: int = Field(default=0, ge=0)


@register("layer", "resnet_block", positional=("channels",))
class ResnetBlock(Params):
    """A pre-activation (v2) bottleneck residual block with `channels` output
    channels (4x the bottleneck width), downsampling by `stride` (§5.3)."""

    channels: PositiveInt
    stride: PositiveInt = 1


@register("layer", "resnet_v2", positional=("stages",))
class ResnetV2(Params):
    """The first `stages` stages of ResNet-50 v2, randomly initialised
    (§5.3, Fig 5.3: the first 3 blocks give a 1024-channel spatial map);
    `width` scales the channel counts (1.0 = the standard 64/256/512/1024)."""

    stages: int = Field(default=3, ge=1, le=4)
    width: float = Field(default=1.0, gt=0)


# ---- activations and regularisers ----------------------------------------------------
@register("layer", "relu")
class Relu(Params):
    """max(0, x) (§5.3: makes embeddings non-negative, so sets only grow)."""


@register("layer", "tanh")
class Tanh(Params):
    """Hyperbolic tangent (the GPS fork's alternative to ReLU, §3.4.2)."""


@register("layer", "elu")
class Elu(Params):
    """Exponential linear unit (an activation choice for §6.5's networks)."""


@register("layer", "dropout", positional=("p",))
class Dropout(Params):
    """Zero each unit with probability `p` during training (§3.3.4)."""

    p: Probability


@register("layer", "bottleneck", positional=("units",))
class Bottleneck(Params):
    """A narrow interface between modules, with dropout (§3.3.4, §3.4.3: 12
    units, dropout 0.2 = keep 0.8)."""

    units: PositiveInt
    dropout: Probability = 0.0


@register("layer", "normalize")
class Normalize(Params):
    """Scale each vector to unit L2 norm (TECNet's embeddings, §6.5)."""


# ---- shape and pooling -----------------------------------------------------------
@register("layer", "spatial_softmax")
class SpatialSoftmax(Params):
    """Feature points: the expected (x, y) of each channel's softmax (§3.4.3)."""


@register("layer", "spatial_map")
class SpatialMap(Params):
    """Expose the feature map at this point as `<embedding>.spatial` (§5.3:
    `phi_s,spatial`, used for localisation heatmaps)."""


@register("layer", "mean_pool")
class MeanPool(Params):
    """Global average over spatial positions (§5.3: map -> vector embedding)."""


@register("layer", "max_pool", positional=("kernel",))
class MaxPool(Params):
    """Max pooling over `kernel` windows with stride equal to the kernel
    (Fig 5.3b: MaxPool(3))."""

    kernel: Kernel = (2, 2)


@register("layer", "flatten")
class Flatten(Params):
    """Flatten all but the batch dimension (App. B.1: 3x3x64 -> 576)."""


@register("layer", "concat", positional=("other",))
class Concat(Params):
    """Concatenate another input of the module (by parameter or observation
    name) to the features (§3.4.2: the end-effector state)."""

    other: Path


@register("layer", "stack", positional=("other",))
class Stack(Params):
    """Stack another image on the channel axis (App. B.1: the first and last
    frames of a reference, 33x30x6)."""

    other: Path


# ---- object-centric layers -----------------------------------------------------------
@register("layer", "attention_slots", positional=("attention",))
class AttentionSlots(Params):
    """Concatenate a declared attention's slot positions ν to the features:
    K soft (training) or argmax (test) boxes of the attended proposals
    (§4.3.2, Fig 4.3)."""

    attention: Decl("attention")


@register("layer", "object_pointer", positional=("objects",))
class ObjectPointer(Params):
    """The object-centric pick-and-place head (§6.4.2, App. B.1): softmax
    weights over `objects` object positions give the grasp point (their
    weighted (x, y) in training, the argmax object at test); the weights and
    features pass through a dense layer to the place point (x, y)."""

    objects: PositiveInt
    coords: int = Field(default=2, ge=1, le=3)


# ---- heads ---------------------------------------------------------------------------
@register("layer", "action")
class Action(Params):
    """Linear head sized to the world's action space: the robot's actuators
    (§3.4.3: joint torques)."""


@register("layer", "categorical", positional=("n",))
class Categorical(Params):
    """A softmax over `n` discrete actions (App. B.1: 6 grid actions);
    sampled in training rollouts, argmax at test."""

    n: PositiveInt


@register("layer", "gaussian")
class Gaussian(Params):
    """A diagonal Gaussian over the world's action space (PPO's policy head,
    §3.4.4):
    the mean is linear; the log standard deviation is a learned vector that
    starts at log(`init_std`)."""

    init_std: float = Field(default=0.5, gt=0)
    mode: Literal["state_independent"] = "state_independent"
