"""Fixtures for the compiler tests."""

from __future__ import annotations

import pytest
from compiler_helpers import ROOT


@pytest.fixture(autouse=True)
def _at_root(monkeypatch: pytest.MonkeyPatch) -> None:
    # spans in golden files are relative to the repository root
    monkeypatch.chdir(ROOT)
