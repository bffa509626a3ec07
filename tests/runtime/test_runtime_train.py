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
from compodsl.runtime.plan import make_plan
from compodsl.runtime.train import (
    EpochRows,
    Interrupted,
    TrainConfig,
    WorldData,
    _batch_loss,
    resolve_precision,
    train_round,
)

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
    ran: list[int] = []  # the epochs the resumed call trains: from its checkpoint on, not from the start
    resumed = train_round(program, resumed_bank, _noise_data(program), _cfg(), tmp_path / "part",
                          on_epoch=lambda row: ran.append(int(row["epoch"])))
    assert ran == list(range(2, len(whole.rows)))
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


def test_updates_cap_the_rounds_epochs(tmp_path: Path) -> None:
    """48 training rows at batch 16 are 3 steps an epoch: 7 updates allow 2 epochs of the 60."""
    program = compodsl.compile(TINY)
    cfg = _cfg(updates=7, patience=100)
    data = _noise_data(program)
    assert cfg.epochs_for(data) == 2 and _cfg().epochs_for(data) == 60
    hist = train_round(program, program.new_bank(0), data, cfg, tmp_path / "r0")
    assert len(hist.rows) == 2


def _image_data(program: compodsl.Program, n: int = 12) -> dict[str, WorldData]:
    """Random observations of every training world of an image spec, the image as bytes."""
    gen = torch.Generator().manual_seed(0)
    data = {}
    for w in program.train_worlds():
        obs: dict[str, torch.Tensor] = {}
        for k, shape in program.policy(w).obs_shapes().items():
            obs[k] = (torch.randint(0, 256, (n, *shape), generator=gen, dtype=torch.uint8) if k == "image"
                      else torch.randn((n, *shape), generator=gen))
        action = torch.randn(n, program.compilation.need_shapes().action_size(w), generator=gen)
        data[w.name] = WorldData(obs, action, torch.arange(0, n - 4), torch.arange(n - 4, n))
    return data


def test_uint8_images_train_as_their_unit_floats(tmp_path: Path) -> None:
    """Images are kept as bytes and scaled per batch: the same training as float images in [0, 1]."""
    program = compodsl.compile(Path(__file__).parents[2] / "specs/modular/reach_colors.compo")
    as_bytes = _image_data(program)
    as_floats = {w: WorldData({**d.obs, "image": d.obs["image"].float() / 255.0}, d.action, d.train_rows,
                              d.val_rows) for w, d in as_bytes.items()}
    a = train_round(program, program.new_bank(0), as_bytes, _cfg(epochs=2, batch=4, lr=1e-3), tmp_path / "b")
    b = train_round(program, program.new_bank(0), as_floats, _cfg(epochs=2, batch=4, lr=1e-3), tmp_path / "f")
    assert [r["val_loss"] for r in a.rows] == [r["val_loss"] for r in b.rows]
    assert a.rows[0]["val_loss"] != a.rows[1]["val_loss"]  # it trained


def test_bf16_forward_trains_close_to_float32(tmp_path: Path) -> None:
    """bfloat16 autocast changes the arithmetic (8-bit mantissa), not what is learned:
    the round's losses differ from float32's but stay within a few percent."""
    program = compodsl.compile(TINY)
    data = _noise_data(program)
    f32 = train_round(program, program.new_bank(0), data, _cfg(epochs=4, patience=100), tmp_path / "f32")
    b16 = train_round(program, program.new_bank(0), data, _cfg(epochs=4, patience=100, precision="bf16"),
                      tmp_path / "b16")
    a, b = [r["train_loss"] for r in f32.rows], [r["train_loss"] for r in b16.rows]
    assert a != b
    assert all(abs(x - y) <= 0.05 * x for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize(("amx", "avx512_bf16", "expected"),
                         [(True, False, "bf16"), (False, True, "bf16"), (False, False, "fp32")])
def test_auto_precision_follows_the_cpus_native_bf16(monkeypatch: pytest.MonkeyPatch, amx: bool, avx512_bf16: bool,
                                                     expected: str) -> None:
    """`precision = "auto"` trains in bf16 only where the CPU has it in hardware
    (emulated bf16 was 8x slower than fp32 on an AVX2-only EPYC); the explicit
    settings are taken as given on every CPU."""
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    assert resolve_precision("auto") == expected
    assert resolve_precision("fp32") == "fp32"
    if expected == "bf16":
        assert resolve_precision("bf16") == "bf16"
    else:
        with pytest.warns(RuntimeWarning, match="without native bf16"):
            assert resolve_precision("bf16") == "bf16"


def test_a_spec_may_ask_for_auto_precision() -> None:
    text = TINY.read_text()
    assert "train {" in text
    spec = compodsl.parse(text.replace("train {", 'train {\n  precision = "auto"', 1), str(TINY))
    assert make_plan(compodsl.compile(spec), "quick").train.precision == "auto"


def test_the_step_loss_is_the_mean_of_each_worlds_mean_squared_error() -> None:
    """The training step's loss (gathered once per epoch, summed per root module) equals the
    per-world form: the mean over worlds of each world's mean over rows of the squared error summed
    over action dims, on the rows the epoch's order gives, wrapping worlds with fewer rows."""
    program = compodsl.compile(TINY)
    bank = program.new_bank(0).eval()
    data = _noise_data(program)
    first = next(iter(data))
    data[first] = WorldData(data[first].obs, data[first].action, torch.arange(0, 20), data[first].val_rows)
    policy = program.grouped(list(data), bank)
    gen = torch.Generator().manual_seed(3)
    orders = {w: d.train_rows[torch.randperm(len(d.train_rows), generator=gen)] for w, d in data.items()}
    epochs = {w: EpochRows(d, orders[w][torch.arange(0, 64) % len(orders[w])]) for w, d in data.items()}
    for start in (0, 16, 48):
        got = _batch_loss(policy, epochs, start, 16)
        per_world = []
        for w, d in data.items():
            rows = orders[w][torch.arange(start, start + 16) % len(orders[w])]
            pred = program.policy(w, bank=bank)({k: v[rows] for k, v in d.obs.items()})
            per_world.append(((pred - d.action[rows]) ** 2).sum(-1).mean())
        assert torch.allclose(got, torch.stack(per_world).mean(), rtol=1e-6, atol=0), start
