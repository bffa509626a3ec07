"""Fixtures for the torch-lowering tests."""

from __future__ import annotations

import pytest
from lower_helpers import ROOT


@pytest.fixture(autouse=True)
def _at_root(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
