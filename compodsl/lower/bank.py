"""The ModuleBank: one `nn.Module` per (DoV, value), shared by identity.

A world's policy is composed of bank members, so `task[black]` in
`arm3/black` and in `arm4/black` is the *same object* and its weights are tied
without any copying. Each member records the spec span of its module
declaration, each layer the span of its layer. Initial weights are seeded per
member from (seed, member name), so adding a DoV value does not change the
others' initialisation, and two runs' members can be recombined.
"""

from __future__ import annotations

import zlib
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from compodsl import ir
from compodsl.lower.layers import BuildContext, build_layer
from compodsl.passes.infer_shapes import EmbeddingShapes, FamilyShapes, MemberShapes, layer_params, slot_output
from compodsl.spans import Span

if TYPE_CHECKING:
    from compodsl.program import Program


class BankModule(nn.Module):
    """One member of a module family (or one embedding): a layer pipeline on named inputs."""

    def __init__(self, name: str, pipeline: ir.Pipeline, names: tuple[str, ...], shapes: MemberShapes,
                 spec: ir.Spec, span: Span | None, family: str, dov: str | None, value: str | None,
                 root: ir.Spec | None = None) -> None:
        super().__init__()
        self.name = name
        self.family = family
        self.dov = dov
        self.value = value
        self.span = span
        self.input_names = names
        self.input_shapes = shapes.inputs
        self.out_shape = shapes.out
        self.spatial_in = tuple(len(s) == 3 for s in shapes.inputs)
        self.spatial_out = len(shapes.out) == 3
        slots = {}
        for layer in pipeline.layers:
            if layer.name == "attention_slots":
                att = str(layer_params(layer, spec).attention)  # type: ignore[union-attr]
                slots[att] = slot_output(att, spec, root or spec)
        ctx = BuildContext(dict(zip(names, shapes.inputs, strict=False)), span, slots)
        outs = shapes.layers[1:] + (shapes.out,)
        self.layers = nn.ModuleList(
            build_layer(layer.name, layer_params(layer, spec), s_in, s_out, ctx, layer.span or span)
            for layer, s_in, s_out in zip(pipeline.layers, shapes.layers, outs, strict=False))
        # A member that reads one image: (the layers up to the first with a flat input, its
        # convolutions and spatial softmax; the rest), the two parts of `forward_blocks`.
        k = next((i for i, sh in enumerate(shapes.layers) if len(sh) != 3), None) \
            if self.spatial_in[:1] == (True,) and not any(self.spatial_in[1:]) and not self.spatial_out else None
        self.image_part = None if k is None else (list(self.layers[:k]), list(self.layers[k:]))

    def forward(self, inputs: list[Tensor]) -> Tensor:
        env = self._env(inputs)
        x = env[self.input_names[0]]
        for layer in self.layers:
            x = layer(x, env)
        return x.permute(0, 2, 3, 1) if self.spatial_out else x

    def _env(self, inputs: list[Tensor]) -> dict[str, Tensor]:
        """The inputs by name, images as (B, C, H, W) views of their (B, H, W, C) rows."""
        return {n: x.permute(0, 3, 1, 2) if spatial else x
                for n, x, spatial in zip(self.input_names, inputs, self.spatial_in, strict=False)}

    def forward_blocks(self, blocks: list[list[Tensor]]) -> Tensor:
        """The member on several worlds' blocks of rows, concatenated in order: its image
        part once per block (convolutions are compute-bound, and on these CPUs faster on one
        world's block than on a concatenation), the layers after it once on all the rows."""
        if self.image_part is None or len(blocks) == 1:
            outs = [self(inputs) for inputs in blocks]
            return outs[0] if len(outs) == 1 else torch.cat(outs)
        image_layers, flat_layers = self.image_part
        envs, heads = [], []
        for inputs in blocks:
            env = self._env(inputs)
            x = env[self.input_names[0]]
            for layer in image_layers:
                x = layer(x, env)
            envs.append(env)
            heads.append(x)
        env = {n: torch.cat([e[n] for e in envs]) for n in self.input_names[1:]}  # the image: read above only
        x = torch.cat(heads)
        for layer in flat_layers:
            x = layer(x, env)
        return x

    def extra_repr(self) -> str:
        return f"{self.name}, from {self.span}" if self.span else self.name


def member_seed(seed: int, name: str) -> int:
    return (seed * 1_000_003 + zlib.crc32(name.encode())) % (2**31)


class ModuleBank(nn.Module):
    """Every bank member of a program, keyed `family[value]` (or the family name when shared)."""

    def __init__(self) -> None:
        super().__init__()
        self.members = nn.ModuleDict()
        self.embeddings = nn.ModuleDict()

    @classmethod
    def build(cls, program: Program, seed: int = 0) -> ModuleBank:
        bank = cls()
        c = program.compilation
        table = c.need_shapes()
        worlds = c.need_worlds()
        for fs in table.families.values():
            dov = fs.family.dov
            values: tuple[str | None, ...] = (None,)
            if dov is not None:
                info = worlds.dov(dov)
                assert info is not None
                values = info.values
            for v in values:
                label = fs.family.label(v)
                bank.members[label] = bank._member(fs, v, label, c.spec, seed)
        for name, es in table.embeddings.items():
            bank.embeddings[name] = bank._embedding(es, c.spec, seed)
        return bank

    @staticmethod
    def _member(fs: FamilyShapes, value: str | None, label: str, spec: ir.Spec, seed: int) -> BankModule:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(member_seed(seed, label))
            return BankModule(label, fs.pipeline, fs.input_names, fs.member(value), fs.owner, fs.family.decl.span,
                              fs.family.name, fs.family.dov, value, spec)

    @staticmethod
    def _embedding(es: EmbeddingShapes, spec: ir.Spec, seed: int) -> BankModule:
        name = es.decl.name
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(member_seed(seed, "embedding:" + name))
            return BankModule(name, es.pipeline, es.names, MemberShapes(es.inputs, es.layers, es.out), es.owner,
                              es.decl.span, name, None, None, spec)

    def member(self, family: str, value: str | None) -> BankModule:
        return self.members[family if value is None else f"{family}[{value}]"]  # type: ignore[return-value]
