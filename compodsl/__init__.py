"""compodsl: a declarative language and compiler for compositional robot learning.

Front door of the Python API (DESIGN.md, "Contracts"):

    spec = compodsl.parse(text, "x.compo")   # one file -> IR (imports not followed)
    spec = compodsl.load("specs/modular/reach_colors.compo")  # with its imports
    text = compodsl.format(spec)             # canonical DSL text

Stages, one module each: `parser` (text -> AST), `resolve` (AST -> IR),
`formatter` (AST or IR -> text), `jsonio` (IR <-> JSON).
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from compodsl import ir
from compodsl.errors import CompoError, Diagnostic

try:
    __version__ = version("compodsl")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+source"

__all__ = ["CompoError", "Diagnostic", "__version__", "compile", "format", "ir", "load", "parse"]


def parse(text: str, filename: str = "<string>") -> ir.Spec:
    """Parse and resolve one file's text. Names from imports stay unchecked."""
    from compodsl.parser import parse_source
    from compodsl.resolve import resolve_source

    return resolve_source(parse_source(text, filename))


def load(path: str | Path, lib: list[str | Path] | None = None) -> ir.Spec:
    """Load a spec file with all its imports; raise CompoError listing every error.
    Warnings (`W...` diagnostics) are issued as `CompoWarning`s and the spec is returned."""
    from compodsl.errors import warn
    from compodsl.resolve import Loader, env_lib_paths

    loader = Loader(lib_paths=[Path(p) for p in (lib or [])] + env_lib_paths())
    spec = loader.load(Path(path))
    if loader.errors or spec is None:
        raise CompoError(loader.errors or [Diagnostic("E103", f"cannot load {path}")])
    for d in loader.diagnostics:
        warn(d, loader.sources)
    return spec


def format(spec: ir.Spec) -> str:  # noqa: A001 - the contract's name
    """Canonical DSL text of an IR spec (`parse(format(s)) == s`)."""
    from compodsl.formatter import format_spec

    return format_spec(spec)


def compile(spec: ir.Spec | str | Path, universe: str | None = None, seed: int = 0) -> Any:  # noqa: A001
    """Check a spec with every compiler pass and return its `Program` (compodsl.program)."""
    from compodsl.program import compile as compile_program

    return compile_program(spec, universe=universe, seed=seed)
