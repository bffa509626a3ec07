"""Fixtures for the crafting-world tests: the shipped world, compiled once."""

from __future__ import annotations

import pytest
from compodsl_grid import GridModel, compile_world
from grid_helpers import LIBRARY

import compodsl
from compodsl import ir
from compodsl.sequences import TaskProgram


@pytest.fixture(scope="session")
def spec() -> ir.Spec:
    return compodsl.load(LIBRARY)


@pytest.fixture(scope="session")
def model(spec: ir.Spec) -> GridModel:
    return compile_world(spec)


@pytest.fixture(scope="session")
def program(spec: ir.Spec) -> TaskProgram:
    return TaskProgram.from_spec(spec)

