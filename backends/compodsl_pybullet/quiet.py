"""Import PyBullet without its banner.

PyBullet's C extension prints "pybullet build time: ..." from its module
initialisation. In the build installed here (3.2.7) it goes to fd 2, other
builds write it with `printf` to fd 1; either way it is C-level output that
Python's `sys.stdout` / `sys.stderr` never see, so redirecting those does
nothing, and it lands in the CLI's own output (`compodsl export`, `compodsl
worlds --format json` once a plugin is loaded). The import therefore runs
with fds 1 and 2 pointed at /dev/null (`os.dup2`), and C's stdio buffers are
flushed (`fflush(NULL)`) before they are restored: when stdout is a pipe, C
buffers a `printf` and would otherwise write it to the real stdout later,
usually at exit.
"""

from __future__ import annotations

import ctypes
import os
import sys
from types import ModuleType

FDS = (1, 2)


def import_pybullet() -> ModuleType:
    """`import pybullet` with whatever its initialisation prints to fds 1 and 2 discarded.
    A Python exception from the import still propagates (after the fds are restored)."""
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()
    _flush_c_stdio()  # what C wrote before the import still goes where it was meant to
    try:
        saved = [os.dup(fd) for fd in FDS]
    except OSError:  # a closed fd: nothing to protect
        import pybullet

        return pybullet
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in FDS:
            os.dup2(devnull, fd)
        try:
            import pybullet
        finally:
            _flush_c_stdio()
    finally:
        for fd, keep in zip(FDS, saved, strict=True):
            os.dup2(keep, fd)
            os.close(keep)
        os.close(devnull)
    return pybullet


def _flush_c_stdio() -> None:
    """fflush(NULL): write out every C stdio buffer while it still goes to /dev/null."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to call (not expected on Linux or macOS)
        pass
