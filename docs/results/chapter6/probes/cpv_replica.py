"""CPV-Full in plain torch, to compare observations under the whole objective (docs/results/chapter6.md,
"Why CPV underfits"): g on stacked first/last frames, the policy on [f(o_t), g(ref) - g(o_0, o_t)],
L_IL + L_Hom + L_Pair (triplets, margin 1), batches as `compodsl.cpv.training_batch` builds them
(a random step of random training pairs, each pair either way round). Prints held-out losses and
the mean norms of g(ref) and f(o_t) (are 0-255 frames blowing the activations up?).

    python docs/results/chapter6/probes/cpv_replica.py KIND STEPS LR      KIND: rgb255 | rgb1 | onehot | ego
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from common import CHANNELS, DATA, observe, tower
from torch import nn

Batch = dict[str, torch.Tensor]


def main(kind: str, steps: int, lr: float) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    train_idx, val_idx = DATA.split(0.1)
    ch = CHANNELS[kind]
    g, f = tower(kind, 2 * ch), tower(kind, ch)
    head = nn.Sequential(nn.LazyLinear(256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 6))
    sides = [(DATA.states, DATA.actions, DATA.offsets), (DATA.ref_states, DATA.ref_actions, DATA.ref_offsets)]

    def batch(pairs: np.ndarray, rng: np.random.Generator) -> Batch:
        flip, u = rng.random(len(pairs)) < 0.5, rng.random(len(pairs))

        def pick(ref_side: np.ndarray, at: Callable[[np.ndarray], np.ndarray]) -> torch.Tensor:
            st = sides[0][0].take(at(sides[0][2]))
            st.put(np.flatnonzero(ref_side), sides[1][0].take(at(sides[1][2])[ref_side]))
            return observe(st, kind)

        def step(o: np.ndarray) -> np.ndarray:
            return o[pairs] + (u * (o[pairs + 1] - 1 - o[pairs])).astype(np.int64)

        def first(o: np.ndarray) -> np.ndarray:
            return o[pairs]

        def last(o: np.ndarray) -> np.ndarray:
            return o[pairs + 1] - 1

        act = np.where(flip, sides[1][1][step(sides[1][2])], sides[0][1][step(sides[0][2])])
        return {"now": pick(flip, step), "e0": pick(flip, first), "eT": pick(flip, last),
                "r0": pick(~flip, first), "rT": pick(~flip, last), "a": torch.from_numpy(act.astype(np.int64))}

    def G(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return g(torch.cat([a, b], 1))

    def objective(b: Batch) -> dict[str, torch.Tensor]:
        gref, gprog, gdemo = G(b["r0"], b["rT"]), G(b["e0"], b["now"]), G(b["e0"], b["eT"])
        feat = f(b["now"])
        return {"il": F.cross_entropy(head(torch.cat([feat, gref - gprog], 1)), b["a"]),
                "hom": F.triplet_margin_loss(gprog + G(b["now"], b["eT"]), gdemo, gdemo.roll(1, 0), margin=1.0),
                "pair": F.triplet_margin_loss(gdemo, gref, gref.roll(1, 0), margin=1.0),
                "|g|": gref.norm(dim=1).mean().detach(), "|f|": feat.norm(dim=1).mean().detach()}

    rng, vr = np.random.default_rng(0), np.random.default_rng(12345)
    held = [batch(vr.choice(val_idx, 256, replace=False), vr) for _ in range(4)]
    objective(held[0])  # size the lazy layers
    opt = torch.optim.Adam([*g.parameters(), *f.parameters(), *head.parameters()], lr=lr)
    print(f"CPV-Full replica, {kind}, lr {lr}", flush=True)
    t0 = time.process_time()
    for s in range(1, steps + 1):
        o = objective(batch(rng.choice(train_idx, 256, replace=False), rng))
        loss = o["il"] + o["hom"] + o["pair"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if s % max(1, steps // 5) == 0:
            with torch.no_grad():
                v = [objective(b) for b in held]
            msg = " ".join(f"{k} {np.mean([float(x[k]) for x in v]):.3f}" for k in v[0])
            print(f"  step {s}: train il {o['il'].item():.3f} | held-out {msg} | cpu {time.process_time() - t0:.0f} s",
                  flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), float(sys.argv[3]))
