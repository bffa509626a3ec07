"""The installed command line answers and checks the shipped specs."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "compodsl", *args], capture_output=True, text=True, cwd=ROOT)


def test_version() -> None:
    out = run("--version")
    assert out.returncode == 0
    assert out.stdout.startswith("compodsl ")


def test_check_shipped_specs() -> None:
    out = run("check", "specs")
    assert out.returncode == 0, out.stdout + out.stderr


def test_check_missing_file_is_usage_error() -> None:
    out = run("check", "no/such.compo")
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
