"""Diagnostics: one error root, a code per mistake, text and JSON rendering.

Every stage reports problems as `Diagnostic`s carrying a span, an `E###` code,
a message (what was found, what was expected) and a hint (what to do). A stage
that finds several problems raises one `CompoError` holding all of them, so a
user sees every mistake of a file in one run.
"""

from __future__ import annotations

import difflib
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from compodsl.spans import Span

Severity = Literal["error", "warning"]


@dataclass(frozen=True)
class Diagnostic:
    code: str
    message: str
    span: Span | None = None
    hint: str | None = None
    severity: Severity = "error"
    # Import chain leading to the file of `span`, outermost first.
    chain: tuple[Span, ...] = ()

    def to_json(self) -> dict[str, object]:
        s = self.span
        return {
            "file": s.file if s else None,
            "line": s.line if s else None,
            "column": s.column if s else None,
            "end_line": s.end_line if s else None,
            "end_column": s.end_column if s else None,
            "severity": self.severity,
            "code": self.code,
            "message": self.message,
            "hint": self.hint,
        }

    def render(self, sources: SourceMap | None = None) -> str:
        """`file:line:col: error[E104]: message`, the source line with a caret
        under the span, the import chain (innermost importer first), the hint."""
        where = f"{self.span}: " if self.span else ""
        lines = [f"{where}{self.severity}[{self.code}]: {self.message}"]
        text = sources.line(self.span) if (sources and self.span) else None
        if text is not None and self.span is not None:
            shown = "".join(" " if ch == "\t" or not ch.isprintable() else ch for ch in text)
            gutter = f"{self.span.line:>4} | "
            lines.append((gutter + shown).rstrip())
            start = min(max(1, self.span.column), len(shown) + 1)
            end = self.span.end_column if self.span.end_line == self.span.line else len(shown) + 1
            width = max(1, min(end, len(shown) + 1) - start)
            lines.append(" " * (len(gutter) + start - 1) + "^" * width)
        for link in reversed(self.chain):
            lines.append(f"  imported from {link}")
        if self.hint:
            lines.append(f"  hint: {self.hint}")
        return "\n".join(lines)


class CompoError(Exception):
    """Root of every compodsl error; holds one or more diagnostics."""

    stage = "compodsl"

    def __init__(self, diagnostics: Diagnostic | Sequence[Diagnostic]):
        if isinstance(diagnostics, Diagnostic):
            diagnostics = [diagnostics]
        self.diagnostics: list[Diagnostic] = list(diagnostics)
        super().__init__(self.diagnostics[0].message if self.diagnostics else "error")

    def __reduce__(self) -> tuple[type, tuple[list[Diagnostic]]]:
        return (type(self), (self.diagnostics,))

    def __str__(self) -> str:
        return "\n".join(d.render() for d in self.diagnostics)

    @property
    def first(self) -> Diagnostic:
        return self.diagnostics[0]


class SyntaxCompoError(CompoError):
    stage = "parse"


class ResolveError(CompoError):
    stage = "resolve"


class CompoWarning(UserWarning):
    """A warning diagnostic (`W...`) met by the Python API, which goes on past it; the CLI
    prints the same diagnostic in place."""


def warn(diagnostic: Diagnostic, sources: SourceMap | None = None, stacklevel: int = 3) -> None:
    """Issue a warning diagnostic as a `CompoWarning`, rendered as `compodsl check` renders
    it: with its source line and caret, read from the spec file where no map is given."""
    warnings.warn(diagnostic.render(sources or SourceMap.reading([diagnostic])), CompoWarning, stacklevel=stacklevel)


class SchemaError(CompoError):
    """A spec loaded from JSON does not match the IR models."""

    stage = "json"


class CompileError(CompoError):
    stage = "passes"


class BackendError(CompoError):
    stage = "backend"


@dataclass
class DiagnosticSink:
    """Collects diagnostics during a stage; raises them together at the end."""

    items: list[Diagnostic] = field(default_factory=list)

    def error(self, code: str, message: str, span: Span | None, hint: str | None = None) -> None:
        self.items.append(Diagnostic(code=code, message=message, span=span, hint=hint))

    def extend(self, diagnostics: Iterable[Diagnostic]) -> None:
        self.items.extend(diagnostics)

    def raise_if_any(self, cls: type[CompoError] = CompoError) -> None:
        errors = list(dict.fromkeys(d for d in self.items if d.severity == "error"))
        if errors:
            raise cls(sorted(errors, key=_order))


def _order(d: Diagnostic) -> tuple[str, int, int]:
    s = d.span
    return (s.file, s.line, s.column) if s else ("", 0, 0)


def did_you_mean(name: str, candidates: Iterable[str]) -> str | None:
    """A hint naming the closest candidates, or None when nothing is close."""
    pool = sorted(set(candidates))
    close = difflib.get_close_matches(name, pool, n=3, cutoff=0.6)
    if not close and "." in name:
        close = difflib.get_close_matches(name.rsplit(".", 1)[-1], pool, n=3, cutoff=0.6)
    if not close:
        return None
    return "did you mean " + " or ".join(f"`{c}`" for c in close) + "?"


class SourceMap:
    """File texts by name, so diagnostics can show the offending line."""

    def __init__(self) -> None:
        self._lines: dict[str, list[str]] = {}

    def add(self, file: str, text: str) -> None:
        # Lines as the lexer counts them: only "\n" ends a line (not \f, \v, U+2028).
        self._lines[file] = text.removeprefix("\ufeff").split("\n")

    @classmethod
    def reading(cls, diagnostics: Iterable[Diagnostic]) -> SourceMap:
        """The files the diagnostics' spans point at, read from disk now: for a stage
        that runs after loading and no longer holds the loader's map (the runtime)."""
        sources = cls()
        for d in diagnostics:
            file = d.span.file if d.span else None
            if file is not None and file not in sources._lines:
                try:
                    sources.add(file, Path(file).read_text(encoding="utf-8", errors="replace"))
                except OSError:  # a spec built in memory, or a file gone since: no line to show
                    pass
        return sources

    def line(self, span: Span) -> str | None:
        lines = self._lines.get(span.file)
        if lines is None or not 1 <= span.line <= len(lines):
            return None
        return lines[span.line - 1]
