"""What each choice buys in the image bank's training step (issue 5, reach_colors).

One grouped training step (forward, backward, fused AdamW over the flat
buffer, as `compodsl run` trains) of `reach_colors`' bank: 11 training worlds
x 25 images of 80x64 plus the arm state, the thesis' task module (two 3x3
convolutions, spatial softmax, dense, 12-unit bottleneck). Configurations,
timed in one run on the same data, steps interleaved so that they share the
machine's load:

- `stride1/fp32/elementwise`: the task module as first written (both
  convolutions at stride 1) with the spatial softmax as an elementwise
  product and sum over H*W, float32: the baseline;
- `stride1/fp32`: the same with the spatial softmax as one matmul
  (`compodsl.lower.layers`);
- `fp32`: the shipped module, whose first convolution has stride 2 (as in
  GPS's feature-point network), matmul softmax;
- `fp32/channels_last`: the same with convolutions in channels_last;
- `bf16`: the training forward under bfloat16 autocast (`precision = "bf16"`),
  what `specs/modular/reach_colors.compo` (`precision = "auto"`) trains with
  on a CPU with native bf16;
- `fp32/strided_softmax`, `bf16/strided_softmax`: the spatial softmax as it was
  until session 16, a softmax over the pixels of the channels_last view (the
  strided dimension) and a matmul in the input's dtype, against the
  hand-written `_SpatialSoftmax` that every other configuration uses;
- each of `fp32` and `bf16` at `--threads` threads as well (default 2), for an
  otherwise idle machine.

bf16 pays only where the CPU has it in hardware (AMX or AVX-512 BF16); elsewhere
torch emulates it and it is several times slower than fp32, which is why the
spec asks for `precision = "auto"`. Prints one line per configuration and one
JSON line: ratio = baseline time / the time of the step the spec trains with on
this machine (`auto` resolved, one thread; > 1: faster).

    python bench/image_step.py [--rounds N] [--threads T]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from multiworld import batch_for

import compodsl
from compodsl.lower import layers
from compodsl.lower.flat import FlatParameters
from compodsl.runtime.train import native_bf16, resolve_precision

ROOT = Path(__file__).resolve().parents[1]
SPEC = "specs/modular/reach_colors.compo"


def elementwise_spatial_softmax(self: layers.SpatialSoftmax, x: torch.Tensor, env: dict[str, torch.Tensor]) -> torch.Tensor:
    """The earlier formula: expected x and y by elementwise product and sum."""
    p = torch.softmax(x.flatten(2), dim=-1)
    return torch.cat([(p * self.grid[:, 0]).sum(-1), (p * self.grid[:, 1]).sum(-1)], dim=-1)


def strided_spatial_softmax(self: layers.SpatialSoftmax, x: torch.Tensor, env: dict[str, torch.Tensor]) -> torch.Tensor:
    """Session 15's: the softmax over the pixels of the channels_last view, then one matmul."""
    b, c, h, w = x.shape
    grid = self.grid.to(x.dtype)
    if c > 1 and x.is_contiguous(memory_format=torch.channels_last):
        p = torch.softmax(x.permute(0, 2, 3, 1).reshape(b, h * w, c), dim=1)
        return (grid.t() @ p).reshape(b, 2 * c)
    p = torch.softmax(x.reshape(b, c, -1), dim=-1)
    return (p @ grid).transpose(1, 2).reshape(b, 2 * c)


STRIDE2 = "conv 10 3x3 stride = 2 -> relu"


def stride1_specs(folder: Path) -> Path:
    """A copy of specs/ whose image task module has both convolutions at stride 1."""
    shutil.copytree(ROOT / "specs", folder / "specs")
    lib = folder / "specs" / "lib" / "modules.compo"
    text = lib.read_text()
    assert STRIDE2 in text, "the image task module changed: update this bench"
    lib.write_text(text.replace(STRIDE2, "conv 10 3x3 -> relu"))
    return folder / "specs"


def make_step(precision: str, channels_last: bool, specs: Path = ROOT / "specs") -> Callable[[], float]:
    program = compodsl.compile(specs / Path(SPEC).relative_to("specs"))
    torch.manual_seed(0)
    bank = program.new_bank(seed=0).train()
    if channels_last:  # before flattening: the buffer keeps each weight's layout (converting after would unlink it)
        bank.to(memory_format=torch.channels_last)
    flat = FlatParameters(bank.parameters())
    assert flat.linked()
    opt = torch.optim.AdamW([flat.flat], lr=1e-3, weight_decay=0.005, fused=True)
    obs, targets = batch_for(program, 25, seed=1)
    policy = program.grouped([w.name for w in program.train_worlds()], bank)

    def step() -> float:
        flat.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            out = policy(obs)
        loss = torch.stack([((out[w].float() - targets[w]) ** 2).sum(-1).mean() for w in out]).mean()
        loss.backward()
        opt.step()
        return float(loss.detach())

    return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=5, help="timed steps per configuration")
    ap.add_argument("--threads", type=int, default=2, help="threads of the multi-threaded configurations")
    args = ap.parse_args()
    os.chdir(ROOT)
    shipped = layers.SpatialSoftmax.forward
    Softmax = Callable[[layers.SpatialSoftmax, torch.Tensor, dict[str, torch.Tensor]], torch.Tensor]
    configs: dict[str, tuple[Callable[[], float], int, Softmax]] = {}  # name -> (step, threads, spatial softmax)
    old = stride1_specs(Path(tempfile.mkdtemp(prefix="image_step-")))
    configs["stride1/fp32/elementwise"] = (make_step("fp32", False, old), 1, elementwise_spatial_softmax)
    configs["stride1/fp32"] = (make_step("fp32", False, old), 1, shipped)
    configs["fp32"] = (make_step("fp32", False), 1, shipped)
    configs["fp32/strided_softmax"] = (make_step("fp32", False), 1, strided_spatial_softmax)
    configs["fp32/channels_last"] = (make_step("fp32", True), 1, shipped)
    configs["bf16"] = (make_step("bf16", False), 1, shipped)
    configs["bf16/strided_softmax"] = (make_step("bf16", False), 1, strided_spatial_softmax)
    configs[f"fp32/{args.threads}threads"] = (make_step("fp32", False), args.threads, shipped)
    configs[f"bf16/{args.threads}threads"] = (make_step("bf16", False), args.threads, shipped)
    times: dict[str, list[float]] = {k: [] for k in configs}
    for r in range(args.rounds + 1):  # round 0 warms up
        for name, (step, threads, softmax) in configs.items():
            torch.set_num_threads(threads)
            layers.SpatialSoftmax.forward = softmax  # type: ignore[method-assign, assignment]
            t = time.perf_counter()
            step()
            if r:
                times[name].append(time.perf_counter() - t)
    layers.SpatialSoftmax.forward = shipped  # type: ignore[method-assign]
    shutil.rmtree(old.parent, ignore_errors=True)
    best = {k: min(v) for k, v in times.items()}
    base = best["stride1/fp32/elementwise"]
    for k, v in times.items():
        print(f"{k:26s} min {best[k] * 1e3:7.1f} ms  median {statistics.median(v) * 1e3:7.1f} ms  x{base / best[k]:.2f}")
    spec_step = resolve_precision("auto")
    print(f"native bf16 on this CPU: {native_bf16()}; the spec trains in {spec_step} here")
    print(json.dumps({"bench": "image_step", "ratio": round(base / best[spec_step], 3),
                      "baseline": "stride-1 task module, fp32, elementwise spatial softmax, 1 thread",
                      "candidate": f"the shipped task module, precision auto ({spec_step}), 1 thread",
                      "native_bf16": native_bf16(),
                      "seconds": {k: round(v, 4) for k, v in best.items()}, "rounds": args.rounds,
                      "load": os.getloadavg()[0]}))


if __name__ == "__main__":
    main()
