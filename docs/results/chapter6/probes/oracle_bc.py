"""Behavioural cloning with the task given directly: the current skill as a one-hot beside the
encoder's features, no plan vectors (docs/results/chapter6.md, "Why CPV underfits"). If this also
stays near 1.2, the observation encoder, not the CPV machinery, is what learns slowly.

    python docs/results/chapter6/probes/oracle_bc.py VARIANT STEPS LR [TRAIN_PAIRS]
    VARIANT: rgb255 | rgb1 | onehot | onehot_fullres | rgb1_fullres | ego | rgb255_coord | rgb255_gn | rgb255_coord_gn
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch
from common import CHANNELS, DATA, observe, steps_with_skill, tower
from torch import nn


def conv(i: int, o: int, k: int, s: int, p: int) -> list[nn.Module]:
    return [nn.Conv2d(i, o, k, s, p), nn.ReLU()]


def encoder(variant: str) -> tuple[str, nn.Module]:
    if variant == "rgb1_fullres":  # no downsampling after the per-cell convolution
        return "rgb1", nn.Sequential(*conv(3, 16, 3, 3, 0), *conv(16, 32, 3, 1, 1), *conv(32, 64, 3, 1, 1),
                                     *conv(64, 64, 3, 1, 1), nn.Flatten(), nn.LazyLinear(512))
    if variant == "onehot_fullres":
        return "onehot", nn.Sequential(*conv(9, 32, 3, 1, 1), *conv(32, 64, 3, 1, 1), *conv(64, 64, 3, 1, 1),
                                       nn.Flatten(), nn.LazyLinear(512))
    if variant in ("rgb255_coord", "rgb255_gn", "rgb255_coord_gn"):
        return "rgb255", encoder_plus(variant)
    return variant, tower(variant, CHANNELS[variant])


class Coords(nn.Module):
    """Two channels of each pixel's row and column in [-1, 1] beside the image (CoordConv)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        ys = torch.linspace(-1, 1, h).view(1, 1, h, 1).expand(b, 1, h, w)
        xs = torch.linspace(-1, 1, w).view(1, 1, 1, w).expand(b, 1, h, w)
        return torch.cat([x, ys, xs], 1)


def encoder_plus(variant: str) -> nn.Module:
    """The specs' tower with coordinate channels before each convolution and/or a GroupNorm after it."""
    coord, gn = "coord" in variant, "gn" in variant
    layers: list[nn.Module] = []
    for i, o, k, s, p in ((3, 16, 3, 3, 0), (16, 32, 5, 2, 2), (32, 64, 3, 2, 1)):
        if coord:
            layers.append(Coords())
        layers.append(nn.Conv2d(i + 2 * coord, o, k, s, p))
        if gn:
            layers.append(nn.GroupNorm(8, o))
        layers.append(nn.ReLU())
    return nn.Sequential(*layers, nn.Flatten(), nn.LazyLinear(512))


def main(variant: str, steps: int, lr: float, train_pairs: int) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    tr_idx, tr_sk, tr_a = steps_with_skill(range(0, train_pairs))
    va_idx, va_sk, va_a = steps_with_skill(range(39_000, 40_000))
    kind, enc = encoder(variant)
    head = nn.Sequential(nn.LazyLinear(256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 6))

    def logits(idx: np.ndarray, sk: np.ndarray) -> torch.Tensor:
        x = observe(DATA.states.take(idx), kind)
        return head(torch.cat([enc(x), nn.functional.one_hot(torch.from_numpy(sk), 5).float()], 1))

    logits(tr_idx[:2], tr_sk[:2])  # size the lazy layers
    opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=lr)
    rng = np.random.default_rng(0)
    vi = rng.choice(len(va_idx), 2048, replace=False)
    print(f"{variant} lr {lr}: {train_pairs} training pairs ({len(tr_idx)} steps), held-out pairs 39000-39999", flush=True)
    t0 = time.process_time()
    for s in range(1, steps + 1):
        j = rng.choice(len(tr_idx), 256, replace=False)
        loss = nn.functional.cross_entropy(logits(tr_idx[j], tr_sk[j]), torch.from_numpy(tr_a[j]).long())
        opt.zero_grad()
        loss.backward()
        opt.step()
        if s % max(1, steps // 6) == 0:
            with torch.no_grad():
                v = nn.functional.cross_entropy(logits(va_idx[vi], va_sk[vi]), torch.from_numpy(va_a[vi]).long())
            print(f"  step {s}: train {loss.item():.3f} held-out {v.item():.3f}  cpu {time.process_time() - t0:.0f} s",
                  flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]) if len(sys.argv) > 4 else 8000)
