"""Formatting: surface AST or IR -> canonical DSL text.

Takes an `ast.SourceFile` (`format_source`, keeps every comment) or an
`ir.Spec` (`format_spec`, no comments: the IR is first turned back into an
AST) and prints it in one style: 2-space indents, one statement per line in
blocks, short blocks on one line where the author wrote them so (the IR's are
chosen by rule), calls and lists broken after the bracket with one item per
line and a trailing comma, pipelines filled to 100 columns and broken before
`->`. The output re-parses to the same IR and formatting it again changes
nothing.

Layout is computed by a small Wadler/Prettier document printer: a document is
text, line breaks that are spaces when their group fits, hard breaks, nesting
and fills. Comments are attached to the nearest statement, argument, list
item or layer (leading, trailing, after an opening bracket, or dangling at the
end of a block) and printed with it; a comment forces its group to break.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Union

from compodsl import ast, ir
from compodsl.spans import Span

WIDTH = 100
INDENT = 2


# ---- documents ---------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Line:
    """A break: `flat` when its group is on one line, else newline + indent."""

    flat: str = " "


@dataclass(frozen=True, slots=True)
class Hard:
    """Always a newline; the groups around it break."""


@dataclass(frozen=True, slots=True)
class BreakParent:
    """Prints nothing; the groups around it break (after a trailing comment)."""


@dataclass(frozen=True, slots=True)
class Suffix:
    """Comment text: printed, but takes no room when deciding what fits."""

    text: str


@dataclass(frozen=True, slots=True)
class Nest:
    indent: int
    doc: Doc


@dataclass(frozen=True, slots=True)
class IfBreak:
    broken: Doc
    flat: Doc = ""


@dataclass(slots=True)
class Group:
    """One line if it fits, else every `Line` directly inside breaks."""

    doc: Doc
    broken: bool = field(init=False)

    def __post_init__(self) -> None:
        self.broken = _forces_break(self.doc)


@dataclass(slots=True)
class Fill:
    """Contents and separators alternating; a separator breaks only when the
    next content does not fit on the current line."""

    parts: list[Doc]


Doc = Union[str, list["Doc"], Line, Hard, BreakParent, Suffix, Nest, IfBreak, Group, Fill]

LINE = Line(" ")
SOFT = Line("")
HARD = Hard()
BREAK = BreakParent()


def _forces_break(doc: Doc) -> bool:
    stack: list[Doc] = [doc]
    while stack:
        d = stack.pop()
        if isinstance(d, (Hard, BreakParent)):
            return True
        if isinstance(d, Group):
            if d.broken:
                return True
        elif isinstance(d, list):
            stack.extend(d)
        elif isinstance(d, Nest):
            stack.append(d.doc)
        elif isinstance(d, Fill):
            stack.extend(d.parts)
        elif isinstance(d, IfBreak):
            stack.append(d.broken)
    return False


@dataclass(frozen=True, slots=True)
class _FillAt:
    fill: Fill
    index: int


Cmd = tuple[int, bool, Any]  # indent, broken?, doc or fill step


def render(doc: Doc, width: int = WIDTH) -> str:
    """Lay a document out in `width` columns."""
    out: list[str] = []
    pos = 0
    stack: list[Cmd] = [(0, True, doc)]
    while stack:
        ind, brk, d = stack.pop()
        if isinstance(d, str):
            out.append(d)
            pos += len(d)
        elif isinstance(d, list):
            stack.extend((ind, brk, x) for x in reversed(d))
        elif isinstance(d, Line):
            if brk:
                out.append("\n" + " " * ind)
                pos = ind
            else:
                out.append(d.flat)
                pos += len(d.flat)
        elif isinstance(d, Hard):
            out.append("\n" + " " * ind)
            pos = ind
        elif isinstance(d, Suffix):
            out.append(d.text)
            pos += len(d.text)
        elif isinstance(d, Nest):
            stack.append((ind + d.indent, brk, d.doc))
        elif isinstance(d, IfBreak):
            stack.append((ind, brk, d.broken if brk else d.flat))
        elif isinstance(d, Group):
            if not brk and not d.broken:
                stack.append((ind, False, d.doc))
            else:
                flat = not d.broken and _fits(width - pos, [(ind, False, d.doc)], stack)
                stack.append((ind, not flat, d.doc))
        elif isinstance(d, Fill):
            if not brk:
                stack.extend((ind, False, x) for x in reversed(d.parts))
            elif d.parts:
                stack.append((ind, True, _FillAt(d, 0)))
        elif isinstance(d, _FillAt):
            parts, i = d.fill.parts, d.index
            if i + 2 < len(parts):
                stack.append((ind, True, _FillAt(d.fill, i + 2)))
            if i + 1 < len(parts):
                sep, nxt = parts[i + 1], parts[i + 2]
                must = _forces_break(parts[i]) or _forces_break(sep)
                # Decided now, so measure from where the content will end.
                stack.append((ind, True, _FillSep(sep, nxt, must)))
            content = parts[i]
            stack.append((ind, not _fits(width - pos, [(ind, False, content)], []), content))
        elif isinstance(d, _FillSep):
            flat = not d.must and _fits(width - pos, [(ind, False, [d.sep, d.next])], [])
            stack.append((ind, not flat, d.sep))
        # BreakParent prints nothing
    lines = "".join(out).split("\n")
    return "\n".join(line.rstrip() for line in lines)


@dataclass(frozen=True, slots=True)
class _FillSep:
    sep: Doc
    next: Doc
    must: bool


def _fits(room: int, cmds: list[Cmd], rest: list[Cmd]) -> bool:
    """Does the flat `cmds`, followed by `rest` up to its first possible
    break, fit in `room` columns?"""
    stack = list(cmds)
    rest_at = len(rest)
    in_rest = False
    while room >= 0:
        if not stack:
            if rest_at == 0:
                return True
            rest_at -= 1
            stack.append(rest[rest_at])
            in_rest = True
            continue
        ind, brk, d = stack.pop()
        if isinstance(d, str):
            room -= len(d)
        elif isinstance(d, list):
            stack.extend((ind, brk, x) for x in reversed(d))
        elif isinstance(d, Line):
            if brk:
                return True
            room -= len(d.flat)
        elif isinstance(d, Hard):
            return True
        elif isinstance(d, Nest):
            stack.append((ind + d.indent, brk, d.doc))
        elif isinstance(d, IfBreak):
            stack.append((ind, brk, d.broken if brk else d.flat))
        elif isinstance(d, Group):
            # Groups still to come may break at their first line.
            stack.append((ind, d.broken or (in_rest and brk), d.doc))
        elif isinstance(d, Fill):
            stack.extend((ind, False, x) for x in reversed(d.parts))
        elif isinstance(d, (_FillAt, _FillSep)):
            return True
    return False


def _width(doc: Doc) -> int:
    """Columns of a document laid out flat (first line when it must break)."""
    return len(render(doc, 1 << 30).split("\n")[0])


def _join(docs: Sequence[Doc], sep: Doc) -> list[Doc]:
    out: list[Doc] = []
    for i, d in enumerate(docs):
        if i:
            out.append(sep)
        out.append(d)
    return out


# ---- tokens --------------------------------------------------------------------
NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def number_text(text: str) -> str:
    """Canonical spelling of a number the user wrote: lower-case `e`, no
    leading zeros, no `+` in the exponent. The value is unchanged."""
    t = text.lower()
    if t.isdigit():
        return str(int(t))
    mant, _, exp = t.partition("e")
    if "." in mant:
        whole, frac = mant.split(".", 1)
        mant = (whole.lstrip("0") or "0") + "." + frac
    else:
        mant = mant.lstrip("0") or "0"
    if not exp:
        return mant
    sign = "-" if exp.startswith("-") else ""
    return f"{mant}e{sign}{exp.lstrip('+-').lstrip('0') or '0'}"


def number_value_text(v: int | float) -> str:
    """Text of a non-negative IR number that reads back as the same value
    and type (floats keep a `.` or an exponent; `repr` loses no precision)."""
    if isinstance(v, bool):
        v = int(v)
    if isinstance(v, int):
        return str(v)
    if not math.isfinite(v):
        raise ValueError(f"{v} cannot be written in compodsl")
    return number_text(repr(v))


_ESCAPES = {"\\": "\\\\", '"': '\\"', "\n": "\\n", "\t": "\\t", "\r": "\\r"}


def string_text(value: str) -> str:
    """A string literal reading back as `value`. The parser decodes escapes
    with `unicode_escape`, so once a backslash is needed every non-ASCII
    character is escaped too."""
    if all(ch.isprintable() and ch not in '"\\' for ch in value):
        return '"' + value + '"'
    out = []
    for ch in value:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif " " <= ch <= "~":
            out.append(ch)
        elif ord(ch) < 0x100:
            out.append(f"\\x{ord(ch):02x}")
        elif ord(ch) < 0x10000:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(f"\\U{ord(ch):08x}")
    return '"' + "".join(out) + '"'


# ---- comments -----------------------------------------------------------------
Key = tuple[int, str]  # (id of the node holding the sequence, which sequence)
Pos = tuple[int, int]


@dataclass(frozen=True, slots=True)
class _Box:
    """A sequence of items that comments can sit between."""

    key: Key
    items: tuple[Any, ...]
    start: Pos
    end: Pos

    def holds(self, p: Pos) -> bool:
        return self.start <= p < self.end


def _start(n: Any) -> Pos:
    return (n.span.line, n.span.column)


def _end(n: Any, ends: dict[int, Pos] | None = None) -> Pos:
    """Where node `n` ends; `ends` corrects declarations whose span stops early."""
    return (ends or {}).get(id(n)) or (n.span.end_line, n.span.end_column)


def _closing_braces(src: ast.SourceFile, text: str) -> dict[int, Pos]:
    """Ends of modules and embeddings with `{ pipeline }` bodies: the parser's
    span stops at the last layer, the declaration at the `}` after it."""
    lines = text.splitlines()
    out: dict[int, Pos] = {}
    for d in src.decls:
        if isinstance(d, (ast.Module, ast.Embedding)) and isinstance(d.body, ast.Pipeline):
            line, col = d.span.end_line, d.span.end_column - 1  # 0-based column
            while line <= len(lines):
                rest = lines[line - 1][col:]
                stripped = rest.lstrip()
                if stripped and not stripped.startswith("#"):
                    if stripped.startswith("}"):
                        out[id(d)] = (line, col + len(rest) - len(stripped) + 2)
                    break
                line, col = line + 1, 0
    return out


def _in_order(items: Sequence[Any]) -> tuple[Any, ...]:
    return tuple(sorted(items, key=_start))


def _call_items(call: ast.Call | ast.Layer) -> tuple[Any, ...]:
    """Positional and named arguments in the order they were written."""
    return _in_order([*call.args, *call.kwargs])


_BLOCK_ITEMS: dict[type, str] = {
    ast.Scene: "items", ast.Dov: "items", ast.Observation: "fields", ast.Cost: "terms",
    ast.Universe: "items", ast.Attention: "settings", ast.Rule: "settings", ast.Skill: "items",
    ast.Run: "items", ast.Budget: "settings",
}


def boxes(n: Any, ends: dict[int, Pos] | None = None) -> list[_Box]:
    """The item sequences directly inside node `n`, in source order
    (expressions are looked through down to their calls and lists)."""
    whole = (_start(n), _end(n, ends))
    t = type(n)
    if t in _BLOCK_ITEMS:
        return [_Box((id(n), "items"), tuple(getattr(n, _BLOCK_ITEMS[t])), *whole)]
    if isinstance(n, ast.Call):
        return [_Box((id(n), "args"), _call_items(n), *whole)]
    if isinstance(n, ast.ListExpr):
        return [_Box((id(n), "items"), n.items, *whole)]
    if isinstance(n, (ast.Holdout, ast.TrainWorlds)):
        return [_Box((id(n), "patterns"), n.patterns, *whole)]
    if isinstance(n, ast.Success):
        return [_Box((id(n), "preds"), n.predicates, *whole)]
    if isinstance(n, (ast.Arch, ast.Embedding)):
        body = n.pipeline if isinstance(n, ast.Arch) else n.body
        return [_Box((id(body), "layers"), body.layers, *whole)] if isinstance(body, ast.Pipeline) else []
    if isinstance(n, ast.Module):
        out = []
        mark = _start(n.body)  # comments up to the body stay with the inputs
        if n.inputs:
            out.append(_Box((id(n), "inputs"), n.inputs, _start(n), mark))
        if isinstance(n.body, ast.Pipeline):
            out.append(_Box((id(n.body), "layers"), n.body.layers, mark, _end(n, ends)))
        return out
    if isinstance(n, ast.Tasks):
        lst = n.family.items if isinstance(n.family, ast.Sample) else n.family
        return [_Box((id(lst), "items"), lst.items, _start(lst), _end(lst)),
                _Box((id(n), "settings"), n.settings, _end(lst), _end(n, ends))]
    out = []
    for child in _exprs(n):
        out.extend(boxes(child, ends))
    return out


def _exprs(n: Any) -> tuple[Any, ...]:
    """Sub-expressions of a node without item sequences of its own."""
    if isinstance(n, (ast.Let, ast.Setting, ast.SplitField, ast.Case, ast.KwArg)):
        return (n.value,)
    if isinstance(n, ast.Element):
        return (n.value,)
    if isinstance(n, ast.Predicate):
        return (n.expr,)
    if isinstance(n, ast.BinOp):
        return (n.left, n.right)
    if isinstance(n, ast.Neg):
        return (n.operand,)
    if isinstance(n, ast.Constraint):
        return (n.lhs, n.rhs, n.loss)
    if isinstance(n, ast.Layer):
        return tuple(k.value for k in n.kwargs)
    return ()


@dataclass
class Notes:
    """Where each comment goes, by node identity."""

    leading: dict[int, list[ast.Comment]] = field(default_factory=dict)
    trailing: dict[int, list[ast.Comment]] = field(default_factory=dict)
    opening: dict[Key, list[ast.Comment]] = field(default_factory=dict)
    dangling: dict[Key, list[ast.Comment]] = field(default_factory=dict)
    preamble: list[ast.Comment] = field(default_factory=list)
    ends: dict[int, Pos] = field(default_factory=dict)  # see `_closing_braces`

    def any_inside(self, key: Key) -> bool:
        return bool(self.opening.get(key) or self.dangling.get(key))


def attach(src: ast.SourceFile, header_line: int, ends: dict[int, Pos] | None = None) -> Notes:
    """Give every comment of `src` its place (see `Notes`)."""
    notes = Notes(ends=dict(ends or {}))
    top = _Box((id(src), "decls"), src.decls, (0, 0), (1 << 30, 0))
    for c in src.comments:
        if c.line < header_line:
            notes.preamble.append(c)
        else:
            _attach_in(notes, c, top)
    return notes


def _attach_in(notes: Notes, c: ast.Comment, box: _Box) -> None:
    p = (c.line, c.column)
    prev = None
    for item in box.items:
        if _start(item) <= p < _end(item, notes.ends):
            _attach_inside(notes, c, item)
            return
        if _start(item) > p:
            if not c.own_line and prev is not None and _end(prev, notes.ends)[0] == c.line:
                notes.trailing.setdefault(id(prev), []).append(c)
            elif not c.own_line and prev is None:
                notes.opening.setdefault(box.key, []).append(c)
            else:
                notes.leading.setdefault(id(item), []).append(c)
            return
        prev = item
    if not c.own_line and prev is not None and _end(prev, notes.ends)[0] == c.line:
        notes.trailing.setdefault(id(prev), []).append(c)
    else:
        notes.dangling.setdefault(box.key, []).append(c)


def _attach_inside(notes: Notes, c: ast.Comment, item: Any) -> None:
    p = (c.line, c.column)
    for box in boxes(item, notes.ends):
        if box.holds(p):
            _attach_in(notes, c, box)
            return
    # Between tokens of a single item: keep the comment with that item.
    (notes.leading if c.own_line else notes.trailing).setdefault(id(item), []).append(c)


def header_line(text: str) -> int:
    """Line of the `compodsl N` header: the first line that is not blank or a comment."""
    for i, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if s and not s.startswith("#"):
            return i
    return 1


# ---- printing -------------------------------------------------------------------
@dataclass
class _Run:
    """Consecutive bare names in a block, printed on one line."""

    members: list[ast.Member]

    @property
    def span(self) -> Span:
        a, b = self.members[0].span, self.members[-1].span
        return Span(a.file, a.line, a.column, b.end_line, b.end_column)


_PREC = {"+": 1, "-": 1, "*": 2, "/": 2}


class Printer:
    """Builds the document of a SourceFile. `from_ir` chooses the layout rules
    for trees without a source layout (spans are placeholders)."""

    def __init__(self, notes: Notes, from_ir: bool) -> None:
        self.notes = notes
        self.from_ir = from_ir

    # -- sequences with comments -------------------------------------------------
    def seq(self, key: Key, items: Sequence[Any], docs: Sequence[Doc], sep: Doc, last_sep: Doc,
            line: Doc, blank: bool = False, prefix: str = "") -> tuple[Doc, Doc]:
        """(comments after the opening bracket, the items with their comments).
        `prefix` starts every item but the first, after its leading comments."""
        n = self.notes
        opening: list[Doc] = []
        for i, c in enumerate(n.opening.get(key, ())):
            opening += [Suffix("  " + c.text) if i == 0 else [HARD, Suffix(c.text)], BREAK]
        parts: list[Doc] = []
        prev_end: int | None = None
        for i, (item, doc) in enumerate(zip(items, docs, strict=True)):
            if i:
                parts.append(line)
            for c in n.leading.get(id(item), ()):
                if blank and prev_end is not None and c.line - prev_end >= 2:
                    parts.append(HARD)
                parts += [Suffix(c.text), HARD]
                prev_end = c.line
            if blank and prev_end is not None and item.span.line - prev_end >= 2:
                parts.append(HARD)
            parts += [prefix if i else "", doc, sep if i < len(items) - 1 else last_sep]
            trail = n.trailing.get(id(item), ())
            for j, c in enumerate(trail):
                parts += [Suffix("  " + c.text) if j == 0 else [HARD, Suffix(c.text)], BREAK]
            prev_end = max([_end(item, n.ends)[0], *(c.line for c in trail)])
        for c in n.dangling.get(key, ()):
            if blank and prev_end is not None and c.line - prev_end >= 2:
                parts.append(HARD)
            parts += [HARD if parts else "", Suffix(c.text), BREAK]
            prev_end = c.line
        return opening, parts

    def bracketed(self, key: Key, items: Sequence[Any], docs: Sequence[Doc], open_: str, close: str,
                  trailing_comma: bool = True) -> Doc:
        if not items and not self.notes.any_inside(key):
            return open_ + close
        opening, body = self.seq(key, items, docs, ",", IfBreak(",") if trailing_comma and items else "", LINE)
        return Group([open_, Nest(INDENT, [opening, SOFT, body]), SOFT, close])

    def block(self, node: Any, key: Key, items: Sequence[Any], compact: bool) -> Doc:
        """`{ ... }` of statements: one per line, or all on one line when allowed and it fits."""
        if not items and not self.notes.any_inside(key):
            return "{}"
        line: Doc = LINE if compact else HARD
        rows = items if compact else self.member_runs(items)
        docs = [Fill(_join([m.name.dotted for m in r.members], LINE)) if isinstance(r, _Run) else self.stmt(r)
                for r in rows]
        opening, body = self.seq(key, rows, docs, "", "", line, blank=not self.from_ir and not compact)
        if compact:
            return Group(["{", Nest(INDENT, [opening, LINE, body]), LINE, "}"])
        return ["{", Nest(INDENT, [opening, HARD, body]), HARD, "}"]

    def member_runs(self, items: Sequence[Any]) -> list[Any]:
        """Bare names written on one line stay on one line (filled to the width);
        from the IR, a block's names form one run."""
        n = self.notes
        rows: list[Any] = []
        for item in items:
            last = rows[-1] if rows else None
            if (isinstance(item, ast.Member) and isinstance(last, _Run) and not n.leading.get(id(item))
                    and not n.trailing.get(id(last.members[-1]))
                    and (self.from_ir or item.span.line == last.members[-1].span.end_line)):
                last.members.append(item)
            elif isinstance(item, ast.Member):
                rows.append(_Run([item]))
            else:
                rows.append(item)
        for r in rows:
            if isinstance(r, _Run):  # the run carries its first and last member's comments
                n.leading[id(r)] = n.leading.get(id(r.members[0]), [])
                n.trailing[id(r)] = n.trailing.get(id(r.members[-1]), [])
        return rows

    def compact(self, node: Any, items: Sequence[Any]) -> bool:
        """May this block print on one line? In source: if the author wrote it
        on one line. From the IR: bare-name lists, budgets, single statements."""
        if not self.from_ir:
            return bool(node.span.line == node.span.end_line)
        return isinstance(node, ast.Budget) or len(items) <= 1 or all(isinstance(i, ast.Member) for i in items)

    # -- expressions ----------------------------------------------------------------
    def expr(self, e: Any) -> Doc:
        if isinstance(e, ast.Number):
            return number_text(e.text)
        if isinstance(e, ast.String):
            return string_text(e.value)
        if isinstance(e, ast.Bool):
            return "true" if e.value else "false"
        if isinstance(e, ast.Size):
            return f"{e.rows}x{e.cols}"
        if isinstance(e, ast.Range):
            return f"{number_text(e.lo.text)}..{number_text(e.hi.text)}"
        if isinstance(e, ast.Name):
            return e.dotted
        if isinstance(e, ast.ListExpr):
            return self.bracketed((id(e), "items"), e.items, [self.expr(x) for x in e.items], "[", "]")
        if isinstance(e, ast.Call):
            items = _call_items(e) if not self.from_ir else (*e.args, *e.kwargs)
            return [e.callee.dotted, self.bracketed((id(e), "args"), items, [self.expr(x) for x in items], "(", ")")]
        if isinstance(e, ast.KwArg):
            return [e.name, " = ", self.expr(e.value)]
        if isinstance(e, ast.BinOp):
            # A left-leaning chain of one precedence breaks before each operator together.
            p = _PREC[e.op]
            chain: list[tuple[str, Any]] = []
            head: Any = e
            while isinstance(head, ast.BinOp) and _PREC[head.op] == p:
                chain.append((head.op, head.right))
                head = head.left
            first = self.expr(head)
            if isinstance(head, ast.BinOp):  # lower precedence on the left
                first = ["(", first, ")"]
            rest: list[Doc] = []
            for op, right in reversed(chain):
                r = self.expr(right)
                if isinstance(right, ast.BinOp) and _PREC[right.op] <= p:
                    r = ["(", r, ")"]
                rest += [LINE, f"{op} ", r]
            return Group([first, Nest(INDENT, rest)])
        if isinstance(e, ast.Neg):
            inner = self.expr(e.operand)
            return ["-", ["(", inner, ")"] if isinstance(e.operand, ast.BinOp) else inner]
        raise TypeError(f"not an expression: {type(e).__name__}")

    # -- statements inside blocks -----------------------------------------------
    def stmt(self, s: Any) -> Doc:
        if isinstance(s, ast.Setting):
            return [s.name, " = ", self.expr(s.value)]
        if isinstance(s, ast.Member):
            return s.name.dotted
        if isinstance(s, ast.SplitField):
            return [s.side, " ", s.name, " = ", self.expr(s.value)]
        if isinstance(s, (ast.Holdout, ast.TrainWorlds)):
            word = "holdout " if isinstance(s, ast.Holdout) else "train "
            key = (id(s), "patterns")
            self.hoist_last_trailing(s, s.patterns)
            opening, body = self.seq(key, s.patterns, [p.text for p in s.patterns], ",", "", LINE)
            return Group([word, Nest(INDENT, [opening, HARD if opening else "", body])])
        if isinstance(s, ast.Budget):
            return ["budget ", s.name, " ", self.block(s, (id(s), "items"), s.settings, self.compact(s, s.settings))]
        if isinstance(s, ast.Case):
            return ["case ", s.name, " = ", self.expr(s.value)]
        if isinstance(s, ast.Success):
            key = (id(s), "preds")
            self.hoist_last_trailing(s, s.predicates)
            docs = [self.predicate(p) for p in s.predicates]
            opening, body = self.seq(key, s.predicates, docs, "", "", LINE, prefix="and ")
            return Group(["success ", Nest(INDENT, [opening, HARD if opening else "", body])])
        raise TypeError(f"not a block statement: {type(s).__name__}")

    def hoist_last_trailing(self, stmt: Any, items: Sequence[Any]) -> None:
        """A comment after the last item of an unbracketed list ends the
        statement's line, so it belongs to the statement."""
        if items and self.notes.trailing.get(id(items[-1])):
            moved = self.notes.trailing.pop(id(items[-1]))
            self.notes.trailing[id(stmt)] = moved + self.notes.trailing.get(id(stmt), [])

    def predicate(self, p: ast.Predicate) -> Doc:
        return [self.expr(p.expr), f" {p.change}" if p.change else ""]

    # -- pipelines --------------------------------------------------------------------
    def layer(self, layer: ast.Layer) -> Doc:
        items = _call_items(layer) if not self.from_ir else (*layer.args, *layer.kwargs)
        return _join([layer.name, *(self.expr(a) for a in items)], " ")

    def pipeline_block(self, owner: Any, p: ast.Pipeline) -> Doc:
        key = (id(p), "layers")
        n = self.notes
        docs = [self.layer(x) for x in p.layers]
        arrow: Doc = [LINE, "-> "]
        opening, _ = self.seq(key, (), (), "", "", "")
        noted = n.any_inside(key) or any(n.leading.get(id(x)) or n.trailing.get(id(x)) for x in p.layers)
        if self.from_ir or (owner.span.line == _end(owner, n.ends)[0] and not noted):
            return Group(["{", Nest(INDENT, [LINE, Fill(_join(docs, arrow))]), LINE, "}"])
        # The author's line breaks before `->` are kept; each line is filled.
        lines: list[list[int]] = []
        for i, x in enumerate(p.layers):
            prev = p.layers[i - 1] if i else None
            if prev is None or x.span.line != prev.span.end_line or n.leading.get(id(x)) or n.trailing.get(id(prev)):
                lines.append([])
            lines[-1].append(i)
        body: list[Doc] = []
        for k, line in enumerate(lines):
            if k:
                body.append(HARD)
            for c in n.leading.get(id(p.layers[line[0]]), ()):
                body += [Suffix(c.text), HARD]
            contents = [docs[i] if j or i == 0 else ["-> ", docs[i]] for j, i in enumerate(line)]
            body.append(Fill(_join(contents, arrow)))
            for j, c in enumerate(n.trailing.get(id(p.layers[line[-1]]), ())):
                body += [Suffix("  " + c.text) if j == 0 else [HARD, Suffix(c.text)], BREAK]
        for c in n.dangling.get(key, ()):
            body += [HARD, Suffix(c.text), BREAK]
        return ["{", Nest(INDENT, [opening, HARD, body]), HARD, "}"]

    def body(self, owner: Any, b: ast.Pipeline | ast.ArchUse) -> Doc:
        if isinstance(b, ast.ArchUse):
            return [" = ", b.arch.dotted]
        return [" ", self.pipeline_block(owner, b)]

    def params(self, names: Sequence[str]) -> Doc:
        if not names:
            return "()"
        return Group(["(", Nest(INDENT, [SOFT, _join(list(names), [",", LINE])]), SOFT, ")"])

    # -- declarations -------------------------------------------------------------
    def decl(self, d: Any) -> Doc:
        if isinstance(d, ast.Import):
            return ["import ", string_text(d.path), f" as {d.alias}" if d.alias is not None else ""]
        if isinstance(d, ast.Let):
            return ["let ", d.name, " = ", self.expr(d.value)]
        if isinstance(d, ast.Element):
            return [d.role, " ", d.name, " = ", self.expr(d.value)]
        if isinstance(d, (ast.Scene, ast.Dov, ast.Observation, ast.Cost, ast.Rule)):
            word = {ast.Scene: "scene", ast.Dov: "dov", ast.Observation: "observation",
                    ast.Cost: "cost", ast.Rule: "rule"}[type(d)]
            items = getattr(d, _BLOCK_ITEMS[type(d)])
            return [word, " ", d.name, " ", self.block(d, (id(d), "items"), items, self.compact(d, items))]
        if isinstance(d, ast.Universe):
            return ["universe ", d.name, " = ", " * ".join(n.dotted for n in d.dovs), " ",
                    self.block(d, (id(d), "items"), d.items, self.compact(d, d.items))]
        if isinstance(d, ast.Arch):
            return ["arch ", d.name, self.params(d.params), " ", self.pipeline_block(d, d.pipeline)]
        if isinstance(d, ast.Module):
            inputs = self.bracketed((id(d), "inputs"), d.inputs, [self.expr(x) for x in d.inputs], "(", ")",
                                    trailing_comma=False)
            index = f"[{d.dov.dotted}]" if d.dov is not None else ""
            return ["module ", d.name, index, inputs, " -> ", d.output, self.body(d, d.body)]
        if isinstance(d, ast.Embedding):
            return ["embedding ", d.name, self.params(d.params), self.body(d, d.body)]
        if isinstance(d, ast.Attention):
            index = f"[{d.dov.dotted}]" if d.dov is not None else ""
            return ["attention ", d.name, index, " ",
                    self.block(d, (id(d), "items"), d.settings, self.compact(d, d.settings))]
        if isinstance(d, ast.Constraint):
            same = Group([self.expr(d.lhs), Nest(INDENT, [LINE, "~ ", self.expr(d.rhs)])])
            return Group(["constraint ", d.name, ":", Nest(INDENT, [LINE, same, LINE, "loss ", self.expr(d.loss)])])
        if isinstance(d, ast.Skill):
            params = self.params(d.params) if d.params is not None else ""
            return ["skill ", d.name, params, " ", self.block(d, (id(d), "items"), d.items, self.compact(d, d.items))]
        if isinstance(d, ast.Tasks):
            return ["tasks ", d.name, " = ", self.family(d.family), self.tasks_settings(d)]
        if isinstance(d, ast.Run):
            name = f" {d.name}" if d.name is not None else ""
            return [d.block, name, " ", self.block(d, (id(d), "items"), d.items, self.compact(d, d.items))]
        raise TypeError(f"not a declaration: {type(d).__name__}")

    def family(self, f: ast.ListExpr | ast.Sample) -> Doc:
        if isinstance(f, ast.ListExpr):
            return self.expr(f)
        repl = "" if f.replacement is None else (" with replacement" if f.replacement else " without replacement")
        items = self.expr(f.items)
        tail = ["length ", self.expr(f.length), repl]
        if "\n" in render(["tasks = sample ", items], 1 << 30) or _width(items) > WIDTH - 20:
            return ["sample ", items, " ", tail]  # the list breaks anyway: `] length ...`
        return Group(["sample ", items, Nest(INDENT, [LINE, tail])])

    def tasks_settings(self, d: ast.Tasks) -> Doc:
        key = (id(d), "settings")
        if not d.settings and not self.notes.any_inside(key):
            return ""
        return [" ", self.block(d, key, d.settings, self.compact(d, d.settings))]

    # -- the file ---------------------------------------------------------------------
    def source(self, src: ast.SourceFile) -> Doc:
        key = (id(src), "decls")
        pre: list[Doc] = [[Suffix(c.text), HARD] for c in self.notes.preamble]
        opening, body = self.seq(key, src.decls, [self.decl(d) for d in src.decls], "", "", HARD, blank=True)
        return [pre, f"compodsl {src.version}", opening, HARD, HARD if body else "", body, HARD]


# ---- entry points -----------------------------------------------------------------
def format_source(src: ast.SourceFile, text: str | None = None) -> str:
    """Canonical text of a parsed file, with every comment kept. `text` (the
    source the AST came from) places comments written above the header and
    right after a module's or embedding's closing `}` exactly; without it
    they may move by a line."""
    ends = _closing_braces(src, text) if text is not None else {}
    notes = attach(src, header_line(text) if text is not None else 1, ends)
    return render(Printer(notes, from_ir=False).source(src)).rstrip("\n") + "\n"


def format_text(text: str, file: str = "<string>") -> str:
    """Parse and format; raises SyntaxCompoError when the text does not parse."""
    from compodsl.parser import parse_source

    return format_source(parse_source(text, file), text)


def format_spec(spec: ir.Spec) -> str:
    """Canonical text of an IR spec (`parse(format_spec(s)) == s`)."""
    return format_spec_lines(spec)[0]


def format_spec_lines(spec: ir.Spec) -> tuple[str, list[tuple[int, int]]]:
    """The text and, for each declaration, its first and last line in it."""
    problems = list(print_problems(spec))
    if problems:
        where, message = problems[0]
        raise ValueError(f"cannot format spec: {'/' + '/'.join(map(str, where))}: {message}")
    src = spec_to_ast(spec)
    printer = Printer(Notes(), from_ir=True)
    chunks = [render(printer.decl(d)) for d in src.decls]
    out = [f"compodsl {spec.version}", ""]
    ranges: list[tuple[int, int]] = []
    for i, chunk in enumerate(chunks):
        if i and (type(src.decls[i]) is not type(src.decls[i - 1]) or "\n" in chunk or "\n" in chunks[i - 1]):
            out.append("")
        first = len(out) + 1
        out.extend(chunk.split("\n"))
        ranges.append((first, len(out)))
    return "\n".join(out) + "\n", ranges


# ---- IR -> AST -------------------------------------------------------------------------
_NOWHERE = Span("<ir>", 0, 0, 0, 0)


def _at(node: ir.Node) -> Span:
    """The IR node's span (from the parser or a JSON position) for its AST node."""
    return node.span if node.span is not None else _NOWHERE


def _name(dotted: str, span: Span = _NOWHERE) -> ast.Name:
    return ast.Name(span, tuple(dotted.split(".")))


def _number(v: int | float, span: Span = _NOWHERE) -> ast.Number:
    return ast.Number(span, number_value_text(v))


def value_to_ast(v: Any) -> Any:
    """An IR value as the expression that resolves back to it."""
    at = _at(v)
    if isinstance(v, ir.Number):
        if v.value < 0 or (isinstance(v.value, float) and math.copysign(1.0, v.value) < 0):
            return ast.Neg(at, _number(-v.value, at))
        return _number(v.value, at)
    if isinstance(v, ir.String):
        return ast.String(at, v.value)
    if isinstance(v, ir.Bool):
        return ast.Bool(at, v.value)
    if isinstance(v, ir.Size):
        return ast.Size(at, v.rows, v.cols)
    if isinstance(v, ir.Range):
        return ast.Range(at, _number(v.lo, at), _number(v.hi, at))
    if isinstance(v, ir.Ref):
        return _name(v.text, at)
    if isinstance(v, ir.List):
        return ast.ListExpr(at, tuple(value_to_ast(x) for x in v.items))
    if isinstance(v, ir.Call):
        return ast.Call(at, _name(v.fn, at), tuple(value_to_ast(a) for a in v.args), _kwargs(v.kwargs))
    if isinstance(v, ir.BinOp):
        return ast.BinOp(at, v.op, value_to_ast(v.left), value_to_ast(v.right))
    if isinstance(v, ir.Neg):
        return ast.Neg(at, value_to_ast(v.operand))
    raise TypeError(f"not an IR value: {type(v).__name__}")


def _kwargs(kwargs: Sequence[ir.KwArg]) -> tuple[ast.KwArg, ...]:
    return tuple(ast.KwArg(_at(k), k.name, value_to_ast(k.value)) for k in kwargs)


def _settings(settings: Sequence[ir.Setting]) -> tuple[ast.Setting, ...]:
    return tuple(ast.Setting(_at(s), s.name, value_to_ast(s.value)) for s in settings)


def _pipeline(p: ir.Pipeline) -> ast.Pipeline:
    return ast.Pipeline(_at(p), tuple(
        ast.Layer(_at(x), x.name, tuple(value_to_ast(a) for a in x.args), _kwargs(x.kwargs)) for x in p.layers))


def _body(pipeline: ir.Pipeline | None, arch: ir.Ref | None) -> ast.Pipeline | ast.ArchUse:
    if pipeline is not None:
        return _pipeline(pipeline)
    assert arch is not None
    return ast.ArchUse(_at(arch), _name(arch.text, _at(arch)))


def _patterns(ps: Sequence[ir.WorldPattern]) -> tuple[ast.WorldPattern, ...]:
    return tuple(ast.WorldPattern(_at(p), p.parts) for p in ps)


def _dov_value(v: ir.DovValue) -> ast.Member | ast.Setting:
    if isinstance(v.value, ir.Ref) and v.value.text.rsplit(".", 1)[-1] == v.name:
        return ast.Member(_at(v), _name(v.value.text, _at(v.value)))
    return ast.Setting(_at(v), v.name, value_to_ast(v.value))


def decl_to_ast(d: Any) -> Any:
    from compodsl.resolve import import_alias

    N = _at(d)
    if isinstance(d, ir.Import):
        return ast.Import(N, d.path, None if d.alias == import_alias(d.path) else d.alias)
    if isinstance(d, ir.Let):
        return ast.Let(N, d.name, value_to_ast(d.value))
    if isinstance(d, ir.Element):
        return ast.Element(N, d.role, d.name, value_to_ast(d.value))
    if isinstance(d, ir.Scene):
        return ast.Scene(N, d.name, (*(ast.Member(_at(m), _name(m.text, _at(m))) for m in d.members), *_settings(d.settings)))
    if isinstance(d, (ir.Observation, ir.Cost)):
        fields = d.fields if isinstance(d, ir.Observation) else d.terms
        split = tuple(ast.SplitField(_at(f), f.side, f.name, value_to_ast(f.value)) for f in fields)
        return (ast.Observation if isinstance(d, ir.Observation) else ast.Cost)(N, d.name, split)
    if isinstance(d, ir.Dov):
        return ast.Dov(N, d.name, tuple(_dov_value(v) for v in d.values))
    if isinstance(d, ir.Universe):
        items: list[Any] = list(_settings(d.settings))
        if d.holdout:
            items.append(ast.Holdout(N, _patterns(d.holdout)))
        if d.train:
            items.append(ast.TrainWorlds(N, _patterns(d.train)))
        return ast.Universe(N, d.name, tuple(_name(r.text, _at(r)) for r in d.dovs), tuple(items))
    if isinstance(d, ir.Arch):
        return ast.Arch(N, d.name, d.params, _pipeline(d.pipeline))
    if isinstance(d, ir.Module):
        return ast.Module(N, d.name, _name(d.dov.text, _at(d.dov)) if d.dov is not None else None,
                          tuple(value_to_ast(x) for x in d.inputs), d.output, _body(d.pipeline, d.arch))
    if isinstance(d, ir.Embedding):
        return ast.Embedding(N, d.name, d.params, _body(d.pipeline, d.arch))
    if isinstance(d, ir.Attention):
        return ast.Attention(N, d.name, _name(d.dov.text, _at(d.dov)) if d.dov is not None else None, _settings(d.settings))
    if isinstance(d, ir.Constraint):
        return ast.Constraint(N, d.name, value_to_ast(d.lhs), value_to_ast(d.rhs), value_to_ast(d.loss))
    if isinstance(d, ir.Skill):
        success = [ast.Success(N, tuple(ast.Predicate(_at(p), value_to_ast(p.expr), p.change) for p in d.success))]
        return ast.Skill(N, d.name, d.params, (*(success if d.success else []), *_settings(d.settings)))
    if isinstance(d, ir.Rule):
        return ast.Rule(N, d.name, _settings(d.settings))
    if isinstance(d, ir.Tasks):
        lst = ast.ListExpr(N, tuple(value_to_ast(x) for x in d.items))
        family: ast.ListExpr | ast.Sample = lst
        if d.sample:
            assert d.length is not None
            family = ast.Sample(N, lst, value_to_ast(d.length), d.replacement)
        return ast.Tasks(N, d.name, family, _settings(d.settings))
    if isinstance(d, (ir.Train, ir.Evaluate)):
        budgets = tuple(ast.Budget(_at(b), b.name, _settings(b.settings)) for b in d.budgets)
        cases = tuple(ast.Case(_at(c), c.name, value_to_ast(c.value)) for c in d.cases)
        return ast.Run(N, d.kind, d.name, (*_settings(d.settings), *budgets, *cases))
    raise TypeError(f"not an IR declaration: {type(d).__name__}")


def spec_to_ast(spec: ir.Spec) -> ast.SourceFile:
    return ast.SourceFile(_NOWHERE, spec.version, tuple(decl_to_ast(d) for d in spec.decls), ())


# ---- what the IR may hold but the language cannot write ---------------------------------
Path = tuple[Union[str, int], ...]


def print_problems(spec: ir.Spec) -> Iterator[tuple[Path, str]]:
    """(JSON-pointer path, message) for every part of `spec` that has no DSL
    spelling; `format_spec` refuses such a spec, `jsonio` reports them."""
    for i, d in enumerate(spec.decls):
        yield from _problems(d, ("decls", i))


_NAME_FIELDS = ("name", "output", "alias")


def _problems(node: Any, at: Path) -> Iterator[tuple[Path, str]]:
    if isinstance(node, ir.Import):
        from compodsl.resolve import import_alias

        if node.alias != import_alias(node.path) and not NAME_RE.match(node.alias):
            yield at + ("alias",), f"`{node.alias}` is not a name"
        return
    for f in _NAME_FIELDS:
        v = getattr(node, f, None)
        if isinstance(v, str) and not isinstance(node, (ir.String,)) and not NAME_RE.match(v):
            yield at + (f,), f"`{v}` is not a name (letters, digits and `_`, not starting with a digit)"
    if isinstance(node, ir.Ref):
        for part in node.target.split("."):
            if not NAME_RE.match(part):
                yield at + ("target",), f"`{node.target}` is not a dotted name"
                break
        for j, part in enumerate(node.attrs):
            if not NAME_RE.match(part):
                yield at + ("attrs", j), f"`{part}` is not a name"
    elif isinstance(node, ir.Call):
        if not all(NAME_RE.match(p) for p in node.fn.split(".")):
            yield at + ("fn",), f"`{node.fn}` is not a dotted name"
    elif isinstance(node, ir.Number):
        if not math.isfinite(node.value):
            yield at + ("value",), f"{node.value} is not a finite number"
    elif isinstance(node, ir.Range):
        for end in ("lo", "hi"):
            x = getattr(node, end)
            if not math.isfinite(x) or x < 0:
                yield at + (end,), f"range bounds are written `lo..hi` with numbers >= 0, found {x}"
    elif isinstance(node, ir.Size):
        for end in ("rows", "cols"):
            if getattr(node, end) < 0:
                yield at + (end,), "a size is written `RxC` with whole numbers >= 0"
    elif isinstance(node, ir.WorldPattern):
        if not node.parts:
            yield at + ("parts",), "a world pattern names one value per dov"
        for j, part in enumerate(node.parts):
            if part != "*" and not NAME_RE.match(part):
                yield at + ("parts", j), f"`{part}` is neither a value name nor `*`"
    elif isinstance(node, ir.Layer):
        for j, a in enumerate(node.args):
            ok = isinstance(a, (ir.Size, ir.String, ir.Ref)) or (isinstance(a, ir.Number) and a.value >= 0)
            if not ok:
                yield at + ("args", j), ("a layer's positional argument is a number >= 0, a size, a string "
                                         "or a name; pass other values by name (`name = value`)")
    elif isinstance(node, ir.Pipeline):
        if not node.layers:
            yield at + ("layers",), "a pipeline needs at least one layer"
    elif isinstance(node, (ir.Module, ir.Embedding)):
        if (node.pipeline is None) == (node.arch is None):
            yield at, "give exactly one of `pipeline` and `arch`"
    elif isinstance(node, ir.Universe):
        if not node.dovs:
            yield at + ("dovs",), "a universe is the product of at least one dov"
    elif isinstance(node, ir.Tasks):
        if node.sample and node.length is None:
            yield at + ("length",), "a sampled task family needs a `length` range"
        if not node.sample and (node.length is not None or node.replacement is not None):
            yield at + ("sample",), "`length` and `replacement` only apply when `sample` is true"
    if isinstance(node, (ir.Arch, ir.Embedding, ir.Skill)) and node.params:
        for j, p in enumerate(node.params):
            if not NAME_RE.match(p):
                yield at + ("params", j), f"`{p}` is not a name"
    for fname in type(node).model_fields:
        if fname == "span":
            continue
        v = getattr(node, fname)
        if isinstance(v, ir.Node):
            yield from _problems(v, at + (fname,))
        elif isinstance(v, tuple):
            for j, x in enumerate(v):
                if isinstance(x, ir.Node):
                    yield from _problems(x, at + (fname, j))


__all__ = [
    "WIDTH", "format_source", "format_spec", "format_spec_lines", "format_text", "number_text",
    "print_problems", "render", "spec_to_ast", "string_text",
]

