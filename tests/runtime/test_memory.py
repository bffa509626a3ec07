"""`keep_freed_memory` (compodsl.runtime.memory): blocks a step frees are the next step's,
not pages given back to the kernel and faulted in again. Each case runs in a fresh
process: the setting is process-wide and cannot be undone."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

# eighty 1 MiB tensors a "step", touched and freed: under glibc's defaults the trim threshold
# is twice the mmap threshold, which rises as large blocks are freed to 32 MiB at most, so the
# 80 MiB freed at the heap's top is always given back and the next step faults it in again
STEPS = """
import json, resource, sys, torch
from compodsl.runtime.memory import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "1" else None
def step():
    blocks = [torch.ones(1 << 18) for _ in range(80)]
    del blocks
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


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's heap")
def test_freed_blocks_are_reused_without_page_faults() -> None:
    kept = _faults_per_step(True)
    if not kept["applied"]:
        pytest.skip("not glibc: keep_freed_memory changes nothing here")
    default = _faults_per_step(False)
    assert default["faults"] > 5000  # 80 MiB of 4 KiB pages (20,480) faulted in again each step, most of them
    assert kept["faults"] < 50
