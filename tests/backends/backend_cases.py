"""Shared cases for the backend tests: specs and envs are built once per test session."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import compodsl  # noqa: E402
from compodsl import ir  # noqa: E402
from compodsl.envs import CompoEnv, make_env  # noqa: E402
from compodsl.worlds import WorldSpace, universes  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
BACKENDS = ("mujoco", "pybullet")
CHAPTER3 = sorted((ROOT / "specs" / "modular").glob("*.compo"))


def chapter3_worlds() -> list[tuple[str, str]]:
    """(spec file, world) for every world of every universe of the shipped Chapter 3 specs."""
    out = []
    for f in CHAPTER3:
        spec = load(f)
        for u in universes(spec):
            out.extend((str(f.relative_to(ROOT)), w.name) for w in WorldSpace(spec, u))
    return out


_SPECS: dict[Path, ir.Spec] = {}
_ENVS: dict[tuple[str, str, str], CompoEnv] = {}


def load(path: Path | str) -> ir.Spec:
    p = (ROOT / path).resolve()
    if p not in _SPECS:
        _SPECS[p] = compodsl.load(p)
    return _SPECS[p]


def env_for(spec_file: str, world: str, backend: str) -> CompoEnv:
    key = (spec_file, world, backend)
    if key not in _ENVS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _ENVS[key] = make_env(load(spec_file), world, backend)
    return _ENVS[key]


REACH_COLORS = "specs/modular/reach_colors.compo"

