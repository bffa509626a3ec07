"""Fixtures for the crafting-world tests: the shipped world and the CPV-Full
program, compiled once."""

from __future__ import annotations

import pytest
import torch
from compodsl_grid import GridModel, compile_world
from grid_helpers import LIBRARY, ROOT

import compodsl
from compodsl import ir
from compodsl.program import Program, compile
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



@pytest.fixture(scope="session")
def full() -> Program:
    """specs/cpv/crafting.compo (CPV-Full), compiled."""
    torch.set_num_threads(1)
    return compile(ROOT / "specs" / "cpv" / "crafting.compo")


@pytest.fixture(scope="session")
def world(full: Program) -> GridModel:
    return compile_world(full.spec)
