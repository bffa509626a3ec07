"""The run's C heap setting: freed memory stays in the process for the next step.

A training step frees and allocates the same activations, gradients and batch
tensors again every step. glibc's malloc serves a block above its mmap threshold
(128 KiB at start, raised as large blocks are freed) with a fresh mapping that it
unmaps on free, and gives the heap's free top back to the kernel past its trim
threshold (twice the mmap threshold); so each step touched many of its tensors in
new pages again, and the kernel zeroed each page on its first touch: about 4,000
page faults and 9 ms of system time in a 90 ms step of `reach_colors`' training
(`bench/allocator.py`). With the threshold fixed at glibc's largest, 32 MiB, and
trimming off, the blocks a step frees are the next step's.

Blocks over 32 MiB (a round's collected images, say) are still mapped and given
back when freed, so the heap does not grow round by round; what the process keeps
is its peak heap of smaller blocks, which training holds anyway.
"""

from __future__ import annotations

import ctypes
import sys

# mallopt(3) parameters, from glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_LARGEST_MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc refuses more on 64-bit (HEAP_MAX_SIZE / 2)


def keep_freed_memory() -> bool:
    """Keep blocks up to 32 MiB in glibc's heap and stop trimming it, for every later
    allocation of this process; True where it took effect (glibc), False elsewhere
    (macOS, musl, Windows: nothing changes). Process-wide and not undone: glibc has
    no getter to restore its earlier, dynamically adjusted thresholds from."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library the process runs on
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    # musl's mallopt is a stub returning 0; glibc returns 1 on success
    return bool(mallopt(_M_MMAP_THRESHOLD, _LARGEST_MMAP_THRESHOLD) == 1 and mallopt(_M_TRIM_THRESHOLD, 2**31 - 1) == 1)
