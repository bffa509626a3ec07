# mypy: disable-error-code="valid-type"
"""Parts of object-centric attention slots (§4.3): where object proposals
come from, how a proposal is described, how slots start.
"""

from __future__ import annotations

from pydantic import Field

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Decl, PositiveInt, Thing


@register("proposals", "instance_masks", positional=("camera",))
class InstanceMasks(Params):
    """Task-independent attention from the simulator (§4.3.1): one proposal per
    object visible to `camera` in its segmentation, as a crop and a box
    `g(o_i)`, up to `max` proposals (cdevin/objectattention: 60); objects
    smaller than `min_pixels` are dropped."""

    camera: Decl("camera")
    max: PositiveInt = 60
    min_pixels: PositiveInt = 4


@register("featurizer", "color_histogram")
class ColorHistogram(Params):
    """A fixed featurizer: the crop's joint RGB histogram with `bins` bins per
    channel, unit-normalised (§4.4.1: stands in for the thesis' ImageNet
    features, which cannot be downloaded here)."""

    bins: int = Field(default=4, ge=2, le=16)


@register("featurizer", "embedding_features", positional=("embedding",))
class EmbeddingFeatures(Params):
    """Features from an embedding declared in a spec (e.g. Grasp2Vec's
    `phi_o`, §5.3), applied to each crop resized to `crop` x `crop` pixels
    and unit-normalised (§4.3.2: f(o_i)/‖f(o_i)‖)."""

    embedding: Decl("embedding")
    crop: int = Field(default=64, ge=8, le=512)


@register("init", "example", positional=("object",))
class Example(Params):
    """Initialise a slot's attention vector from one example of `object`
    (§4.3.2: "one example crop of the desired object")."""

    object: Thing
