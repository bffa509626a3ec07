"""Grid (crafting world) backend for compodsl (thesis §6.4.1, issue 6).

Compiles a spec's crafting scene (`grid_world`, `grid_agent`, `grid_object`
elements and `rule` blocks) into lookup tables (`world.compile_world`), steps
many worlds at once in numpy (`dynamics.step_batch`) or one with scalar code
(`dynamics.step_one`), renders the thesis' 33x30x3 images with a status row
(`state.render`), and wraps both as a Gymnasium env (`env.GridEnv`) and a
vectorised batch (`env.VectorGrid`).

The plugin object is `GridBackend` (entry point `compodsl_grid:GridBackend`).
Crafting worlds are not physics scenes, so it compiles from the spec itself:
`GridBackend().make_env(spec)`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from compodsl import ir
from compodsl.backend import Capabilities
from compodsl.errors import BackendError, Diagnostic
from compodsl.sequences import Skill
from compodsl_grid.env import GridEnv, VectorGrid
from compodsl_grid.state import GridState, render
from compodsl_grid.world import ACTIONS, GridError, GridModel, compile_world

__all__ = ["ACTIONS", "GridBackend", "GridEnv", "GridError", "GridModel", "GridState", "VectorGrid",
           "compile_world", "render"]

_ONLY = "the grid backend runs crafting worlds only"


class GridBackend:
    """The `grid` plugin: crafting worlds from the spec, as Gymnasium envs."""

    name = "grid"
    capabilities = Capabilities(
        elements={"grid_world": None, "grid_object": None, "grid_agent": None},
        observations=frozenset({"grid_image"}),
        features=frozenset({"vectorised", "rules"}),
    )

    def compile(self, spec: ir.Spec) -> GridModel:
        return compile_world(spec)

    def make_env(self, spec: ir.Spec, world: Any = None, task: Sequence[Skill] = (), horizon: int | None = None,
                 **options: Any) -> GridEnv:
        """One Gymnasium env of the spec's crafting world (`world` is its
        universe's only world; accepted for the core's `make_env` signature)."""
        return GridEnv(compile_world(spec), task, horizon or _horizon(spec), **options)

    def vector_env(self, spec: ir.Spec, n: int) -> VectorGrid:
        return VectorGrid(compile_world(spec), n)

    def build(self, scene: Any) -> Any:
        raise BackendError(Diagnostic("E430", f"{_ONLY}; they are compiled from the spec, not from a physics scene",
                                      getattr(scene, "span", None), "use `GridBackend().make_env(spec)`"))

    def export(self, scene: Any, out: Path) -> list[Path]:
        raise BackendError(Diagnostic("E430", f"{_ONLY}, which have no engine files to export", None,
                                      "render a frame instead: `compodsl_grid.render`"))


def _horizon(spec: ir.Spec) -> int:
    for owner in [spec, *spec.library.values()]:
        for u in owner.of_kind(ir.Universe):
            for s in u.settings:
                if s.name == "horizon" and isinstance(s.value, ir.Number):
                    return int(s.value.value)
    return 160
