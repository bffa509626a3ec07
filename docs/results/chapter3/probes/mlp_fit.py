"""Can a plain MLP fit one world's expert labels from the full state, outside the modular network?

Reads a round's collected data (`RUN/data/round0/arm3__push.npz`), holds out every tenth
episode, standardises the observation fields, trains a 3-layer ReLU MLP of WIDTH with Adam
(1e-3, batch 256) on the squared action error, and prints the unexplained share (squared error
over the labels' second moment, as `fit_worlds.py`) on the training and held-out episodes.

    python docs/results/chapter3/probes/mlp_fit.py DATA.npz [WIDTH] [EPOCHS]
"""

from __future__ import annotations

import sys

import numpy as np
import torch
from torch import nn


def main(path: str, width: int, epochs: int) -> None:
    torch.manual_seed(0)
    d = np.load(path)
    fields = sorted(k for k in d.files if k.startswith("obs."))
    x = np.concatenate([d[k].reshape(len(d[k]), -1) for k in fields], 1).astype(np.float32)
    y, episode = d["action"].astype(np.float32), d["episode"]
    val = episode % 10 == 0
    x = (x - x[~val].mean(0)) / (x[~val].std(0) + 1e-6)
    xt, yt, xv, yv = (torch.tensor(a) for a in (x[~val], y[~val], x[val], y[val]))
    net = nn.Sequential(nn.Linear(x.shape[1], width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                        nn.Linear(width, width), nn.ReLU(), nn.Linear(width, y.shape[1]))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    print(f"{path}: {int((~val).sum())} training rows ({len(set(episode[~val].tolist()))} episodes), "
          f"{int(val.sum())} held out; fields {', '.join(fields)}")

    def unexplained(xs: torch.Tensor, ys: torch.Tensor) -> float:
        with torch.no_grad():
            return float(((net(xs) - ys) ** 2).sum(1).mean() / (ys ** 2).sum(1).mean())

    for epoch in range(epochs):
        for batch in torch.randperm(len(xt)).split(256):
            loss = ((net(xt[batch]) - yt[batch]) ** 2).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        if epoch % max(1, epochs // 8) == 0 or epoch == epochs - 1:
            print(f"epoch {epoch:4d}: unexplained, training episodes {unexplained(xt, yt):.3f}, "
                  f"held-out episodes {unexplained(xv, yv):.3f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 256, int(sys.argv[3]) if len(sys.argv) > 3 else 200)
