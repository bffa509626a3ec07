"""What storing demonstrations compressed costs: one DAgger round's files of a finished `compodsl run`
(one .npz per world) written and read back the way `compodsl run` does now (`files.write_arrays`,
zlib level 3) and the way it did before (`np.savez`, uncompressed), each 3 times, alternating.

    python docs/results/chapter3/probes/data_files.py RUN_DIR/data/round0
"""

from __future__ import annotations

import io
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from compodsl.runtime import files


def savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    files.write_bytes(path, buf.getvalue())


def main(round_dir: Path) -> None:
    data = {p.name: files.read_arrays(p) for p in sorted(round_dir.glob("*.npz"))}
    raw = sum(a.nbytes for d in data.values() for a in d.values())
    out = Path(tempfile.mkdtemp(dir=round_dir.parent))
    try:
        for rep in range(3):
            for name, write in (("np.savez", savez), ("write_arrays", files.write_arrays)):
                d = out / name.replace(".", "_")
                d.mkdir(exist_ok=True)
                t = time.perf_counter()
                for w, arrays in data.items():
                    write(d / w, arrays)
                tw = time.perf_counter() - t
                size = sum(p.stat().st_size for p in d.iterdir())
                t = time.perf_counter()
                for w in data:
                    files.read_arrays(d / w)
                tr = time.perf_counter() - t
                print(f"{rep} {name}: {raw / 1e6:.0f} MB of arrays in {len(data)} files -> {size / 1e6:.1f} MB; "
                      f"write {tw:.2f} s, read {tr:.2f} s")
    finally:
        shutil.rmtree(out)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
