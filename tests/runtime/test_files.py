"""The run folder's atomic writes: arrays round-trip exactly, compressed; a
failed write leaves no file behind and names the file it was writing."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest

from compodsl.runtime import files


def test_arrays_round_trip_exactly_and_flat_images_compress(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    images = np.full((200, 64, 80, 3), 214, dtype=np.uint8)  # a grey floor with one block drawn in
    images[:, 20:28, 30:38] = rng.integers(0, 255, (200, 8, 8, 3), dtype=np.uint8)
    arrays = {"obs.image": images, "obs.qpos": rng.normal(size=(200, 3)).astype(np.float32),
              "episode": np.arange(200, dtype=np.int64), "empty": np.zeros((0, 4))}
    path = tmp_path / "round0" / "arm3__red.npz"
    files.write_arrays(path, arrays)
    back = files.read_arrays(path)
    assert back.keys() == arrays.keys()
    for k, a in arrays.items():
        assert back[k].dtype == a.dtype and back[k].shape == a.shape and np.array_equal(back[k], a), k
    with np.load(path, allow_pickle=False) as z:  # a plain .npz to numpy
        assert np.array_equal(z["obs.image"], images)
    assert path.stat().st_size < images.nbytes / 5


def test_a_failed_write_leaves_nothing_and_names_the_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    path = tmp_path / "x.npz"
    with pytest.raises(OSError) as e:
        files.write_arrays(path, {"a": np.zeros(3)})
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(path)
    assert list(tmp_path.iterdir()) == []
