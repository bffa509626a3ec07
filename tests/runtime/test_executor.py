"""The local executor's process pool: its workers do not outlive a killed run."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = """
import multiprocessing, os, signal
from compodsl.runtime.collect import LocalExecutor

if __name__ == "__main__":
    LocalExecutor(2).map(abs, [0, 1, 2, 3])  # four jobs at once: the pool starts both its workers
    print(" ".join(str(w.pid) for w in multiprocessing.active_children()), flush=True)
    os.kill(os.getpid(), signal.SIGKILL)  # no atexit, no pool shutdown: as `kill -9` or the OOM killer
"""


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        with open(f"/proc/{pid}/stat") as f:  # a zombie is gone for our purpose
            return f.read().split(") ")[-1][0] != "Z"
    except (ProcessLookupError, FileNotFoundError):  # gone, before or between the two looks
        return False


def test_pool_workers_exit_when_the_run_is_killed(tmp_path: Path) -> None:
    """Killed with SIGKILL, a run cannot shut its pool down; its spawned workers were
    re-parented and waited on their queues for ever (session 22). They now exit within
    about a second of their parent."""
    script = tmp_path / "killed_run.py"
    script.write_text(SCRIPT)
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    workers = [int(p) for p in r.stdout.split()]
    assert len(workers) == 2 and os.getpid() not in workers, r.stderr[-2000:]
    deadline = time.monotonic() + 10
    while any(alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(p) for p in workers), f"workers {workers} outlived their killed parent"
