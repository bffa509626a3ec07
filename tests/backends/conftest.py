"""Backend tests render headless."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
from backend_cases import REACH_COLORS, load  # noqa: E402

from compodsl import ir  # noqa: E402


@pytest.fixture(scope="session")
def reach_colors() -> ir.Spec:
    return load(REACH_COLORS)
