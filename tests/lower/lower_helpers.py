"""Helpers for the torch-lowering tests: compiled programs and random batches."""

from __future__ import annotations

from pathlib import Path

import torch

import compodsl
from compodsl.passes.infer_shapes import ShapeInference
from compodsl.program import Program

ROOT = Path(__file__).resolve().parents[2]


def program(path: str, seed: int = 0) -> Program:
    return compodsl.compile(str(ROOT / path), seed=seed)


def random_obs(p: Program, world: str, n: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    pol = p.policy(world)
    obs = {k: torch.rand((n,) + s, generator=gen) for k, s in pol.obs_shapes().items()}
    for a in p.spec.of_kind(compodsl.ir.Attention):
        obs[a.name] = torch.rand((n,) + ShapeInference(p.compilation).proposals_shape(a), generator=gen)
    return obs
