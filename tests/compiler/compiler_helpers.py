"""Helpers for the compiler tests: paths and golden files."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SPECS = Path(__file__).resolve().parent / "specs"
GOLDEN = Path(__file__).resolve().parent / "golden"
SHIPPED = sorted(p for p in (ROOT / "specs").rglob("*.compo") if "lib" not in p.parts)


def check_golden(name: str, text: str) -> None:
    """Compare with tests/compiler/golden/NAME; COMPODSL_UPDATE_GOLDEN=1 rewrites it."""
    path = GOLDEN / name
    if os.environ.get("COMPODSL_UPDATE_GOLDEN") or not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    assert text == path.read_text(), f"output differs from golden file {path}"
