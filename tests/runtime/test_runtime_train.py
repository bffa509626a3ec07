"""Training (runtime stage 3) on its own: early stopping keeps the best
epoch, a round resumed mid-way equals the uninterrupted one, and the
weight decay is decoupled from the loss's scale."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import compodsl
from compodsl import checkpoint
from compodsl.runtime.train import Interrupted, TrainConfig, WorldData, train_round

TINY = Path(__file__).parent / "tiny_reach.compo"


def _noise_data(program: compodsl.Program, label_scale: float = 1.0, seed: int = 0) -> dict[str, WorldData]:
    """Random observations with random labels: validation cannot improve for long, so rounds stop early."""
    rng = np.random.default_rng(seed)
    data = {}
    for w in program.train_worlds():
        joints = {"arm2": 2, "arm3": 3}[w.value("robot")]
        n = 60
        obs = {"qpos": rng.standard_normal((n, joints)), "qvel": rng.standard_normal((n, joints)),
               "ee": rng.standard_normal((n, 3)), "blocks": rng.standard_normal((n, 6))}
        data[w.name] = WorldData({k: torch.tensor(v, dtype=torch.float32) for k, v in obs.items()},
                                 torch.tensor(label_scale * rng.standard_normal((n, joints)), dtype=torch.float32),
                                 torch.arange(0, 48), torch.arange(48, 60))
    return data


def _cfg(**kw: object) -> TrainConfig:
    base = dict(seed=0, round=0, epochs=60, batch=16, lr=3e-2, weight_decay=0.0, betas=(0.9, 0.999), patience=3)
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


def _weights(bank: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in bank.state_dict().items()}


def test_early_stopping_keeps_the_best_epoch(tmp_path: Path) -> None:
    program = compodsl.compile(TINY)
    bank = program.new_bank(0)
    hist = train_round(program, bank, _noise_data(program), _cfg(), tmp_path / "r0")
    assert hist.done and len(hist.rows) == hist.best_epoch + 1 + 3 < 60
    assert hist.best == min(r["val_loss"] for r in hist.rows)
    state = json.loads((tmp_path / "r0" / "last" / "state.json").read_text())
    assert state["done"] and state["best_epoch"] == hist.best_epoch
    best = program.new_bank(1)
    checkpoint.load(best, tmp_path / "r0" / "best")
    assert all(torch.equal(a, b) for a, b in zip(_weights(bank).values(), _weights(best).values(), strict=True))


def test_resuming_mid_round_equals_the_uninterrupted_round(tmp_path: Path) -> None:
    program = compodsl.compile(TINY)
    whole_bank = program.new_bank(0)
    whole = train_round(program, whole_bank, _noise_data(program), _cfg(), tmp_path / "whole")
    assert len(whole.rows) >= 3
    with pytest.raises(Interrupted):
        train_round(program, program.new_bank(0), _noise_data(program), _cfg(), tmp_path / "part",
                    stop_after_epoch=2)
    resumed_bank = program.new_bank(0)
    resumed = train_round(program, resumed_bank, _noise_data(program), _cfg(), tmp_path / "part")
    assert [r["val_loss"] for r in resumed.rows] == [r["val_loss"] for r in whole.rows]
    for a, b in zip(_weights(whole_bank).values(), _weights(resumed_bank).values(), strict=True):
        assert torch.equal(a, b)


def test_weight_decay_does_not_depend_on_the_labels_scale(tmp_path: Path) -> None:
    """Adam normalises the data's gradient, so a decoupled decay (AdamW) shrinks the weights by
    (1 - lr * weight_decay) per step whatever the loss's scale; an L2 term added to the gradient would vanish
    against labels 100x larger. One epoch of 12 steps, so the kept (best) epoch is the same in every run."""
    program = compodsl.compile(TINY)
    small, large, plain = program.new_bank(0), program.new_bank(0), program.new_bank(0)
    decayed = _cfg(epochs=1, batch=4, lr=1e-3, weight_decay=10.0)
    train_round(program, small, _noise_data(program, 1.0), decayed, tmp_path / "small")
    train_round(program, large, _noise_data(program, 100.0), decayed, tmp_path / "large")
    train_round(program, plain, _noise_data(program, 1.0), _cfg(epochs=1, batch=4, lr=1e-3), tmp_path / "plain")
    norm = {name: float(torch.cat([v.flatten() for v in _weights(b).values()]).norm())
            for name, b in (("small", small), ("large", large), ("plain", plain))}
    shrink = (1 - 1e-3 * 10.0) ** 12
    assert norm["small"] / norm["plain"] == pytest.approx(shrink, abs=0.02)
    assert norm["large"] / norm["plain"] == pytest.approx(shrink, abs=0.02)
