"""The `compodsl` command line (contracts in DESIGN.md).

Exit codes: 0 ok, 1 the input has errors, 2 usage errors. No input, however
malformed, produces a Python traceback: unexpected exceptions are reported as
internal errors with exit code 3.
"""

from __future__ import annotations

import json
import sys
import warnings
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, TextIO

import typer

import compodsl
from compodsl.errors import CompoWarning, Diagnostic, SourceMap

if TYPE_CHECKING:
    from compodsl import ir
    from compodsl.passes.state import Compilation

app = typer.Typer(
    name="compodsl",
    help="A declarative language and compiler for compositional robot learning.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


class OutputFormat(StrEnum):
    text = "text"
    json = "json"


def _version(value: bool) -> None:
    if value:
        typer.echo(f"compodsl {compodsl.__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool | None, typer.Option("--version", callback=_version, is_eager=True,
                                                    help="Print the version and exit.")] = None,
) -> None:
    """compodsl: check, format and compile .compo spec files."""


def spec_files(paths: list[Path]) -> list[Path]:
    """Expand folders to the .compo files below them, sorted; a missing file
    or an empty selection is a usage error (exit 2)."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            out.extend(sorted(p.rglob("*.compo")))
        else:
            out.append(p)
    missing = [p for p in out if not p.exists()]
    if missing:
        raise _usage(f"no such file: {missing[0]}")
    if not out:
        raise _usage("no .compo files found")
    return out


def _usage(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


LibOption = Annotated[list[Path] | None, typer.Option("--lib", help="Extra library folder for imports (repeatable).")]


@app.command()
def check(
    files: Annotated[list[Path], typer.Argument(help="Spec files or folders of them.")],
    format: Annotated[OutputFormat, typer.Option("--format", help="Diagnostics as text or JSON.")] = OutputFormat.text,
    lib: LibOption = None,
) -> None:
    """Check spec files: syntax, names, imports and parameters; then, for a spec that declares
    a universe, every compiler pass on each of its universes (coverage, module DAGs, shapes)."""
    from compodsl.resolve import Loader, env_lib_paths

    paths = spec_files(files)
    diagnostics: list[Diagnostic] = []
    sources = SourceMap()
    seen: set[tuple[object, ...]] = set()
    for path in paths:
        loader = Loader(lib_paths=list(lib or []) + env_lib_paths(), sources=sources)
        spec = loader.load(path)
        found = list(loader.diagnostics)
        if spec is not None and not loader.errors:
            found.extend(_pass_diagnostics(spec))
        for d in found:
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
        w = len(diagnostics) - n
        summary = f"{len(paths)} file(s) checked, {n} error(s)" + (f", {w} warning(s)" if w else "")
        typer.echo(summary, err=True)
    raise typer.Exit(1 if any(d.severity == "error" for d in diagnostics) else 0)


def _pass_diagnostics(spec: ir.Spec) -> list[Diagnostic]:
    """What the compiler passes say about each universe of a loaded spec (a library, with no
    universe, has nothing for them to check)."""
    from compodsl.errors import CompoError
    from compodsl.passes import run as run_passes
    from compodsl.worlds import universes

    out: list[Diagnostic] = []
    for u in universes(spec):
        try:
            c = run_passes(spec, universe=u.name)
        except CompoError as e:
            out.extend(e.diagnostics)
        else:
            out.extend(c.warnings)
            out.extend(_plan_diagnostics(c))
    return out


def _plan_diagnostics(compilation: Compilation) -> list[Diagnostic]:
    """What `compodsl run` would refuse in the spec before simulating anything (a task no
    expert demonstrates, a setting of the wrong kind, a baseline of an unknown DoV), and the
    plan's warnings (W630), for each budget of its supervised train block; task-sequence specs (Chapter 6) have their
    own runner and are not planned here."""
    from compodsl import ir
    from compodsl.errors import CompoError
    from compodsl.program import Program
    from compodsl.runtime.plan import NOT_RUN_YET, is_finetune, is_task_sequence, make_plan

    spec = compilation.spec
    supervised = [b for b in spec.of_kind(ir.Train) if not is_finetune(b)]
    if not supervised or not spec.of_kind(ir.Evaluate) or is_task_sequence(spec):
        return []
    program = Program(compilation)
    out: list[Diagnostic] = []
    for budget in [b.name for b in supervised[0].budgets] or ["full"]:
        try:
            out.extend(make_plan(program, budget).warnings)
        except CompoError as e:  # the same mistake in several budgets is reported once, by `check`
            out.extend(d for d in e.diagnostics if d.code not in NOT_RUN_YET)
    return out


# ---- compiler commands (worlds, compile, graph) -------------------------------------
def _compile_or_exit(spec: Path, lib: list[Path] | None, universe: str | None) -> object:
    """Load and compile a spec, or print its diagnostics and exit 1."""
    from compodsl.errors import CompoError
    from compodsl.passes import run as run_passes
    from compodsl.resolve import Loader, env_lib_paths

    if not spec.exists():
        raise _usage(f"no such file: {spec}")
    sources = SourceMap()
    loader = Loader(lib_paths=list(lib or []) + env_lib_paths(), sources=sources)
    ir_spec = loader.load(spec)
    diagnostics = loader.errors
    for d in loader.diagnostics:
        if d.severity != "error":
            typer.echo(d.render(sources), err=True)
    if not diagnostics and ir_spec is not None:
        try:
            return run_passes(ir_spec, universe=universe)
        except CompoError as e:
            diagnostics = e.diagnostics
    for d in diagnostics:
        typer.echo(d.render(sources), err=True)
    raise typer.Exit(1)


UniverseOption = Annotated[str | None, typer.Option("--universe", help="Which universe (default: the trained one).")]


@app.command()
def worlds(
    spec: Annotated[Path, typer.Argument(help="Spec file.")],
    format: Annotated[OutputFormat, typer.Option("--format", help="Text table or JSON list.")] = OutputFormat.text,
    universe: UniverseOption = None,
    lib: LibOption = None,
) -> None:
    """List the worlds of a universe with their split (train / holdout)."""
    from compodsl.passes.state import Compilation

    c = _compile_or_exit(spec, lib, universe)
    assert isinstance(c, Compilation)
    table, plan = c.need_worlds(), c.need_splits()
    if format is OutputFormat.json:
        out = sys.stdout
        out.write("[")
        for i, w in enumerate(table.space):
            item = {"name": w.name, "values": w.as_dict(), "split": plan.split(w)}
            out.write(("," if i else "") + "\n  " + json.dumps(item))
        out.write("\n]\n" if len(table.space) else "]\n")
        return
    for w in table.space:
        typer.echo(f"{w.name}\t{plan.split(w)}")


@app.command(name="compile")
def compile_(
    spec: Annotated[Path, typer.Argument(help="Spec file.")],
    dump_after: Annotated[str | None, typer.Option("--dump-after", help="Print the state after this pass.")] = None,
    universe: UniverseOption = None,
    lib: LibOption = None,
) -> None:
    """Run the compiler passes; print a summary or the state after one pass."""
    from compodsl.errors import CompoError
    from compodsl.passes import NAMES, dump_of
    from compodsl.passes.state import Compilation

    if dump_after is not None and dump_after not in NAMES:
        try:
            dump_of(dump_after)
        except CompoError as e:
            raise _usage(e.first.message + (f"; {e.first.hint}" if e.first.hint else "")) from None
    c = _compile_or_exit(spec, lib, universe)
    assert isinstance(c, Compilation)
    for w in c.warnings:
        typer.echo(w.render(), err=True)
    if dump_after is not None:
        typer.echo(dump_of(dump_after)(c))
        return
    for name in NAMES:
        typer.echo(f"== after {name}")
        typer.echo(dump_of(name)(c))


@app.command()
def graph(
    spec: Annotated[Path, typer.Argument(help="Spec file.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="FILE.dot, FILE.png or FILE.svg")],
    universe: UniverseOption = None,
    lib: LibOption = None,
) -> None:
    """Draw the module DAG (shared modules visibly shared) and the world grid."""
    from compodsl.passes.figure import write_graph
    from compodsl.passes.state import Compilation

    if output.suffix.lower() not in (".dot", ".png", ".svg", ".pdf"):
        raise _usage(f"cannot write `{output.suffix or output.name}`: give -o FILE.dot, FILE.png or FILE.svg")
    c = _compile_or_exit(spec, lib, universe)
    assert isinstance(c, Compilation)
    write_graph(c, output)
    typer.echo(f"wrote {output}", err=True)


@app.command()
def fmt(
    files: Annotated[list[Path], typer.Argument(help="Spec files or folders of them.")],
    check: Annotated[bool, typer.Option("--check", help="Write nothing; list files that would change, exit 1 if any.")] = False,
    write: Annotated[bool, typer.Option("--write", "-w", help="Rewrite the files in place.")] = False,
) -> None:
    """Print spec files in canonical form (gofmt semantics); comments are kept."""
    import shutil

    from compodsl.errors import CompoError
    from compodsl.formatter import format_text
    from compodsl.parser import parse_source

    if check and write:
        raise _usage("--check and --write exclude each other")
    paths = spec_files(files)
    failed = changed = False
    sources = SourceMap()
    for path in paths:
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            typer.echo(Diagnostic("E103", f"cannot read {path}: {getattr(e, 'strerror', None) or e}").render(), err=True)
            failed = True
            continue
        sources.add(str(path), text)
        try:
            out = format_text(text, str(path))
            parse_source(out, str(path))  # never write text that does not parse back
        except CompoError as e:
            for d in e.diagnostics:
                typer.echo(d.render(sources), err=True)
            failed = True
            continue
        if out == text:
            if not check and not write:
                typer.echo(out, nl=False)
            continue
        changed = True
        if check:
            typer.echo(str(path))
        elif write:
            tmp = path.with_name(path.name + ".fmt-tmp")
            tmp.write_text(out, encoding="utf-8")
            shutil.copymode(path, tmp)
            tmp.replace(path)
            typer.echo(f"formatted {path}", err=True)
        else:
            typer.echo(out, nl=False)
    raise typer.Exit(1 if failed or (check and changed) else 0)


@app.command()
def schema() -> None:
    """Print the JSON Schema of the spec IR (what JSON specs must match)."""
    from compodsl.jsonio import json_schema

    typer.echo(json.dumps(json_schema(), indent=2))


# ---- backend commands (export, render) ------------------------------------------------
def _scene_spec_or_exit(spec: Path, lib: list[Path] | None) -> tuple[object, SourceMap]:
    """Load a spec (imports followed) for scene lowering, or print its diagnostics and exit 1."""
    from compodsl.resolve import Loader, env_lib_paths

    if not spec.exists():
        raise _usage(f"no such file: {spec}")
    sources = SourceMap()
    loader = Loader(lib_paths=list(lib or []) + env_lib_paths(), sources=sources)
    ir_spec = loader.load(spec)
    for d in loader.diagnostics:
        typer.echo(d.render(sources), err=True)
    if loader.errors or ir_spec is None:
        raise typer.Exit(1)
    return ir_spec, sources


BackendOption = Annotated[str, typer.Option("--backend", help="Simulator backend plugin (mujoco, pybullet).")]


@app.command()
def export(
    spec: Annotated[Path, typer.Argument(help="Spec file.")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Folder to write the engine files into.")],
    backend: BackendOption = "mujoco",
    world: Annotated[list[str] | None, typer.Option("--world", help="World to export (repeatable; default: all).")] = None,
    universe: UniverseOption = None,
    lib: LibOption = None,
) -> None:
    """Write each world's scene as engine files: MJCF for mujoco, URDF for pybullet."""
    from compodsl.backend import check_scene, get_backend
    from compodsl.errors import CompoError
    from compodsl.scene import find_universe, lower
    from compodsl.worlds import WorldSpace

    ir_spec, sources = _scene_spec_or_exit(spec, lib)
    try:
        b = get_backend(backend)
        space = WorldSpace(ir_spec, find_universe(ir_spec, universe))  # type: ignore[arg-type]
        names = world or [w.name for w in space]
        for name in names:
            scene = lower(ir_spec, space.world(name), space.universe.name)  # type: ignore[arg-type]
            diags = check_scene(scene, b)
            if diags:
                raise CompoError(diags)
            for f in b.export(scene, out):
                typer.echo(str(f))
    except CompoError as e:
        for d in e.diagnostics:
            typer.echo(d.render(sources), err=True)
        raise typer.Exit(1) from None


@app.command()
def render(
    spec: Annotated[Path, typer.Argument(help="Spec file.")],
    out: Annotated[Path, typer.Option("-o", "--out", help="PNG file to write.")],
    world: Annotated[list[str] | None, typer.Option("--world", help="World to render (repeatable: a grid; default: all).")] = None,
    backend: BackendOption = "mujoco",
    seed: Annotated[int, typer.Option("--seed", help="Placement seed (world i of a grid uses seed + i).")] = 0,
    columns: Annotated[int, typer.Option("--columns", help="Grid columns.")] = 4,
    universe: UniverseOption = None,
    lib: LibOption = None,
) -> None:
    """Render worlds at their reset state through the first declared camera (a grid for several)."""
    from compodsl.envs import render_worlds
    from compodsl.errors import CompoError

    if out.suffix.lower() != ".png":
        raise _usage(f"the output must be a .png file, found {out}")
    ir_spec, sources = _scene_spec_or_exit(spec, lib)
    try:
        render_worlds(ir_spec, world, backend, out, seed=seed, columns=columns, universe=universe)  # type: ignore[arg-type]
    except CompoError as e:
        for d in e.diagnostics:
            typer.echo(d.render(sources), err=True)
        raise typer.Exit(1) from None
    typer.echo(str(out))


class Budget(StrEnum):
    quick = "quick"
    full = "full"


@app.command(name="run")
def run_(
    spec: Annotated[Path, typer.Argument(help="Spec file with `train` and `evaluate` blocks.")],
    backend: BackendOption = "mujoco",
    budget: Annotated[Budget, typer.Option("--budget", help="The train block's budget.")] = Budget.quick,
    seed: Annotated[int, typer.Option("--seed", help="Run seed (data, initial weights, shuffling).")] = 0,
    out: Annotated[Path | None, typer.Option("-o", "--out", help="Run folder (default runs/SPEC/BACKEND-BUDGET-seedN).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its last checkpoint.")] = False,
    workers: Annotated[int, typer.Option("--workers", help="Processes for collection and evaluation; "
                                         "task-sequence specs: seeds side by side "
                                         "(0: one per CPU at the full budget, inline at quick).")] = 0,
    threads: Annotated[int, typer.Option("--threads", min=1, help="Torch threads for training and evaluation "
                                         "(more pays only on an otherwise idle machine).")] = 1,
) -> None:
    """Collect expert data, train the training worlds jointly, evaluate every world against the baselines, report."""
    from compodsl.errors import CompoError
    from compodsl.runtime.run import RunOptions, default_out
    from compodsl.runtime.run import run as run_pipeline

    if not spec.exists():
        raise _usage(f"no such file: {spec}")
    tty = sys.stderr.isatty()
    opts = RunOptions(spec, backend, budget.value, seed, out, resume, workers, threads, progress=tty, log=not tty)
    try:
        rep = run_pipeline(opts)
    except CompoError as e:
        sources = SourceMap.reading(e.diagnostics)
        for d in e.diagnostics:
            typer.echo(d.render(sources), err=True)
        raise typer.Exit(1) from None
    _run_summary(rep, out or default_out(opts))


class SummaryFormat(StrEnum):
    text = "text"
    md = "md"
    json = "json"


@app.command()
def summary(
    runs: Annotated[list[Path], typer.Argument(help="Finished run folders (or their report.json), e.g. one per seed.")],
    format: Annotated[SummaryFormat, typer.Option("--format", help="text (tables), md (markdown) or json.")] =
    SummaryFormat.text,
) -> None:
    """Many runs' reports as one table: mean ± sd over seeds per spec, backend and budget."""
    from rich.console import Console
    from rich.table import Table

    from compodsl.runtime import summary as over_runs

    try:
        groups = over_runs.summarize(over_runs.load_reports(runs))
    except over_runs.SummaryError as e:
        raise _usage(str(e)) from None
    if format == SummaryFormat.json:
        typer.echo(json.dumps(over_runs.to_json(groups), indent=2))
        return
    if format == SummaryFormat.md:
        typer.echo(over_runs.to_markdown(groups), nl=False)
        return
    console = Console()
    for g in groups:
        methods, rows = over_runs.table(g)
        table = Table(title=f"{over_runs.title(g)}: {g.rows[0].metric if g.rows else ''}, mean ± sd")
        table.add_column("world")
        table.add_column("split")
        for m in methods:
            table.add_column(m, justify="right")
        for w, split, cells in rows:
            table.add_row(w, split, *cells, style="bold" if split == "holdout" else None)
        console.print(table)
        for line in over_runs.describe(g):
            console.print(line)
    for r in over_runs.backend_ratios(groups):
        console.print(r.line())


def _run_summary(rep: dict[str, object], out: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    results = rep["results"]
    assert isinstance(results, list)
    methods = list(dict.fromkeys(r["method"] for r in results))
    table = Table(title=f"{rep['spec']} on {rep['backend']} ({rep['budget']}): {results[0]['metric'] if results else ''}")
    # task-sequence runs (Table 6.1) report evaluation cases over seeds, not worlds
    cases = bool(results) and all("std" in r for r in results)
    table.add_column("case" if cases else "world")
    table.add_column("split")
    for m in methods:
        table.add_column(m, justify="right")
    worlds = list(dict.fromkeys(r["world"] for r in results))
    for w in worlds:
        rows = {r["method"]: r for r in results if r["world"] == w}
        split = next(iter(rows.values()))["split"]
        cells = [("—" if m not in rows else f"{rows[m]['value']:.1f} ± {rows[m]['std']:.1f}" if cases
                  else f"{rows[m]['value']:.3f}") for m in methods]
        table.add_row(w, split, *cells, style="bold" if split == "holdout" else None)
    console = Console()
    console.print(table)
    wall = rep.get("wall_time_s", {})
    assert isinstance(wall, dict)
    console.print("wall time: " + ", ".join(f"{k} {v:.1f}s" for k, v in wall.items()))
    console.print(f"report: {out / 'report.md'}")


_python_show_warning = warnings.showwarning


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: TextIO | None = None, line: str | None = None) -> None:
    """A `CompoWarning` is an already rendered diagnostic: print it as `check` does, without
    Python's `file:line: CompoWarning:` prefix, which points into compodsl, not the spec."""
    if issubclass(category, CompoWarning):
        print(message, file=file or sys.stderr)
        return
    _python_show_warning(message, category, filename, lineno, file, line)


def run() -> None:
    """Console entry point: no traceback ever reaches the user."""
    warnings.showwarning = _show_warning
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
