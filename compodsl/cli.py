"""The `compodsl` command line (contracts in DESIGN.md).

Exit codes: 0 ok, 1 the input has errors, 2 usage errors. No input, however
malformed, produces a Python traceback: unexpected exceptions are reported as
internal errors with exit code 3.
"""

from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

import compodsl
from compodsl.errors import Diagnostic, SourceMap

app = typer.Typer(
    name="compodsl",
    help="A declarative language and compiler for compositional robot learning.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


class OutputFormat(str, Enum):
    text = "text"
    json = "json"


def _version(value: bool) -> None:
    if value:
        typer.echo(f"compodsl {compodsl.__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[Optional[bool], typer.Option("--version", callback=_version, is_eager=True,
                                                    help="Print the version and exit.")] = None,
) -> None:
    """compodsl: check, format and compile .compo spec files."""


def spec_files(paths: list[Path]) -> list[Path]:
    """Expand folders to the .compo files below them, sorted."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            out.extend(sorted(p.rglob("*.compo")))
        else:
            out.append(p)
    return out


def _usage(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


LibOption = Annotated[Optional[list[Path]], typer.Option("--lib", help="Extra library folder for imports (repeatable).")]


@app.command()
def check(
    files: Annotated[list[Path], typer.Argument(help="Spec files or folders of them.")],
    format: Annotated[OutputFormat, typer.Option("--format", help="Diagnostics as text or JSON.")] = OutputFormat.text,
    lib: LibOption = None,
) -> None:
    """Check spec files: syntax, names, imports and parameters."""
    from compodsl.resolve import Loader, env_lib_paths

    paths = spec_files(files)
    missing = [p for p in paths if not p.exists()]
    if missing:
        raise _usage(f"no such file: {missing[0]}")
    if not paths:
        raise _usage("no .compo files found")
    diagnostics: list[Diagnostic] = []
    sources = SourceMap()
    seen: set[tuple[object, ...]] = set()
    for path in paths:
        loader = Loader(lib_paths=list(lib or []) + env_lib_paths(), sources=sources)
        loader.load(path)
        for d in loader.diagnostics:
            key = (d.code, d.message, d.span)
            if key not in seen:  # a broken library is reported once, not per importer
                seen.add(key)
                diagnostics.append(d)
    if format is OutputFormat.json:
        typer.echo(json.dumps([d.to_json() for d in diagnostics], indent=2))
    else:
        for d in diagnostics:
            typer.echo(d.render(sources), err=False)
        n = sum(d.severity == "error" for d in diagnostics)
        summary = f"{len(paths)} file(s) checked, {n} error(s)"
        typer.echo(summary, err=True)
    raise typer.Exit(1 if any(d.severity == "error" for d in diagnostics) else 0)


def run() -> None:
    """Console entry point: no traceback ever reaches the user."""
    try:
        app()
    except SystemExit:
        raise
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except Exception as e:  # noqa: BLE001 - last line of defence for the no-traceback contract
        typer.echo(f"internal error: {type(e).__name__}: {e}\n"
                   "this is a bug in compodsl; please report it with the spec that caused it", err=True)
        sys.exit(3)


if __name__ == "__main__":
    run()
