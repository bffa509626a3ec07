"""`keep_freed_memory` (compodsl.runtime.memory): blocks a step frees are the next step's,
not pages given back to the kernel and faulted in again. Each case runs in a fresh
process: the setting is process-wide and cannot be undone."""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

# eighty 1 MiB blocks a "step", from the C library itself (torch's allocations interleave with
# its own bookkeeping, which decides whether the heap's top is free: a tensor version of this
# faulted 20,000 pages a step in one venv and 1,000 in another). Under glibc's defaults the mmap
# threshold rises to 1 MiB as the first step's blocks are freed and the trim threshold to twice
# that, so the 80 MiB freed at the heap's top is given back and the next step faults it in again
STEPS = """
import ctypes, json, resource, sys
from compodsl.runtime.memory import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "1" else None
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
blocks, size = (ctypes.c_void_p * 80)(), 1 << 20
def step():
    for i in range(80):
        blocks[i] = libc.malloc(size)
        libc.memset(blocks[i], 1, size)
    for i in range(80):
        libc.free(blocks[i])
step(); step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    step()
print(json.dumps({"applied": applied, "faults": (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 20}))
"""


def _faults_per_step(keep: bool) -> dict[str, float]:
    out = subprocess.run([sys.executable, "-c", STEPS, "1" if keep else "0"], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout)  # type: ignore[no-any-return]


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's heap; elsewhere the setting changes nothing")
def test_freed_blocks_are_reused_without_page_faults() -> None:
    kept = _faults_per_step(True)
    assert kept["applied"] is True
    default = _faults_per_step(False)
    assert default["faults"] > 5000  # 80 MiB of 4 KiB pages (20,480) faulted in again each step, most of them
    assert kept["faults"] < 50
