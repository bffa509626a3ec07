"""Atomic writes: every artefact of a run appears whole or not at all.

A file is written next to its destination under a temporary name and
`os.replace`d into place; a folder (a checkpoint) is written as a sibling
and swapped in. An interrupted run therefore never leaves a half-written
file that `--resume` would trust.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


def write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError) and e.filename is None:  # a full disk's failed write names no file
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path: Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


# zlib level of the .npz members. Rendered demonstrations are mostly flat background: a
# reach_colors round (11 worlds x 5,000 images) is 849 MB raw and 16.9 MB at level 3, written
# in about the time np.savez took (its fsync of 849 MB costs what compressing does) and read
# back about 0.2 s slower (docs/results/chapter3.md, "What `compodsl run` does"). Not
# np.savez_compressed: it takes no level, and zlib's default (6) compressed these images
# at half level 3's speed (0.43 against 0.19 s for one world's 77 MB).
COMPRESS_LEVEL = 3


def write_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """A compressed .npz of plain arrays (`np.load` reads it; allow_pickle=False)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=COMPRESS_LEVEL) as z:
        for name, a in arrays.items():
            with z.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)
    write_bytes(path, buf.getvalue())


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@contextmanager
def folder(path: Path) -> Iterator[Path]:
    """Yield a temporary sibling folder to fill; on success it replaces `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
    try:
        yield tmp
        old = path.with_name(f".{path.name}.old")
        if old.exists():
            shutil.rmtree(old)
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
        if old.exists():
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_folder(path: Path, fill: Callable[[Path], object]) -> None:
    with folder(path) as tmp:
        fill(tmp)
