"""Checkpoints: round trip, clear errors on names and shapes, recombination."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from lower_helpers import program, random_obs

from compodsl.checkpoint import CheckpointError, load, read_manifest, recombine, save


def test_round_trip(tmp_path: Path) -> None:
    p = program("specs/modular/reach_positions.compo", seed=0)
    save(p.bank, p, tmp_path)
    manifest = read_manifest(tmp_path)
    assert manifest["spec_sha256"] == p.spec_sha256
    assert set(manifest["modules"]) == set(p.bank.members)
    entry = manifest["modules"]["task[red]"]
    assert entry["file"] == "task.red.safetensors" and entry["span"] == str(p.bank.member("task", "red").span)
    assert (tmp_path / "robot.arm4.safetensors").exists()
    q = program("specs/modular/reach_positions.compo", seed=7)
    obs = random_obs(p, "arm4/red", 3, torch.Generator().manual_seed(0))
    p.bank.eval()
    q.bank.eval()
    assert not torch.allclose(p.policy("arm4/red")(obs), q.policy("arm4/red")(obs))
    load(q.bank, tmp_path)
    assert torch.equal(p.policy("arm4/red")(obs), q.policy("arm4/red")(obs))


def test_missing_module_and_shape_mismatch_are_clear(tmp_path: Path) -> None:
    p = program("specs/modular/reach_positions.compo")
    save(p.bank, p, tmp_path)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    del manifest["modules"]["task[black]"]
    manifest["modules"]["robot[arm4]"]["shapes"]["layers.1.inner.weight"] = [80, 99]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError) as e:
        load(p.bank, tmp_path)
    text = str(e.value)
    assert "has no module `task[black]`" in text
    assert "module `robot[arm4]` tensor `layers.1.inner.weight`: checkpoint has shape 80x99, this program needs 80x20" \
        in text
    with pytest.raises(CheckpointError, match="this program has no module `task\\[purple\\]`"):
        load(p.bank, tmp_path, ["task[purple]"])
    with pytest.raises(CheckpointError, match="no checkpoint manifest"):
        load(p.bank, tmp_path / "nowhere")


def test_modules_from_two_runs_compose_a_new_world(tmp_path: Path) -> None:
    a = program("specs/modular/reach_positions.compo", seed=1)
    b = program("specs/modular/reach_positions.compo", seed=2)
    save(a.bank, a, tmp_path / "a")
    save(b.bank, b, tmp_path / "b")
    c = program("specs/modular/reach_positions.compo", seed=3)
    bank = recombine(c, {"task[black]": tmp_path / "a", "robot[arm4]": tmp_path / "b"})
    composed = c.policy("arm4/black", bank=bank).eval()
    assert torch.equal(composed.part("task").layers[1].inner.weight, a.bank.member("task", "black").layers[1].inner.weight)
    assert torch.equal(composed.part("robot").layers[1].inner.weight, b.bank.member("robot", "arm4").layers[1].inner.weight)
    obs = random_obs(c, "arm4/black", 2, torch.Generator().manual_seed(0))
    a.bank.eval()
    b.bank.eval()
    z = a.bank.member("task", "black")([obs["blocks"], obs["ee"]])
    by_hand = b.bank.member("robot", "arm4")([z, torch.cat([obs["qpos"], obs["qvel"]], -1)])
    assert torch.allclose(composed(obs), by_hand)
