"""JSON in and out of the IR, and the IR's JSON Schema.

`spec_to_json` dumps an `ir.Spec` through pydantic (spans, file name and
loaded library excluded). `spec_from_json` validates JSON text with the same
IR models; every problem is a diagnostic whose message starts with the JSON
pointer of the offending value (`/decls/3/value/kwargs/0/value`) and whose span
is that value's line and column in the JSON text. A JSON spec then gets the
same name and kind checks as a `.compo` file: it is printed as DSL text
(`formatter.format_spec`), parsed and resolved, and each diagnostic is mapped
back to the declaration it came from.

Diagnostic codes of this stage (docs/errors.md lists them):
    E070  the text is not JSON (or is nested too deeply)
    E071  a required field is missing
    E072  a field the IR node does not have
    E073  a missing or unknown `kind` tag
    E074  a value of the wrong type or out of range
    E075  a value the language cannot write (e.g. a negative range bound,
          a module with both a pipeline and an arch)
"""

from __future__ import annotations

import bisect
import dataclasses
import json
import re
from typing import Any

from pydantic import ValidationError

from compodsl import ast, ir
from compodsl.errors import CompoError, Diagnostic, ResolveError, SchemaError, did_you_mean
from compodsl.spans import Span

MAX_JSON_DEPTH = 200


# ---- out -------------------------------------------------------------------------
def spec_to_json(spec: ir.Spec, indent: int | None = 2) -> str:
    """The IR as JSON: every field but spans, the file name and imported specs.
    Non-ASCII text stays readable unless it holds lone surrogates (which a
    string escape like `\\ud800` can make), then everything is escaped."""
    data = spec.model_dump(mode="json")
    text = json.dumps(data, indent=indent, ensure_ascii=False)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        text = json.dumps(data, indent=indent)
    return text


def json_schema() -> dict[str, Any]:
    """JSON Schema of what `spec_to_json` writes and `spec_from_json` reads."""
    return ir.Spec.model_json_schema(mode="serialization")


# ---- positions in JSON text ------------------------------------------------------
_WS = re.compile(r"[ \t\n\r]*")
_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.S)
_SCALAR = re.compile(r"-?(?:\d+)(?:\.\d+)?(?:[eE][+-]?\d+)?|true|false|null|NaN|-?Infinity")


def pointer(path: tuple[str | int, ...]) -> str:
    """RFC 6901 pointer of a path: ("decls", 3, "value") -> "/decls/3/value"."""
    return "".join("/" + str(p).replace("~", "~0").replace("/", "~1") for p in path)


class JsonText:
    """Offsets of every value in a JSON document, by pointer, as spans."""

    def __init__(self, text: str, file: str) -> None:
        self.text, self.file = text, file
        self.values: dict[str, tuple[int, int]] = {}
        self._lines = [0] + [m.end() for m in re.finditer("\n", text)]
        try:
            self._scan(_WS.match(text, 0).end(), "")  # type: ignore[union-attr]
        except (IndexError, ValueError, AttributeError, RecursionError):
            pass  # positions are a courtesy; json.loads already accepted the text

    def _scan(self, i: int, at: str) -> int:
        start = i
        ch = self.text[i]
        if ch in "{[":
            close = "}" if ch == "{" else "]"
            i = self._ws(i + 1)
            index = 0
            while self.text[i] != close:
                if ch == "{":
                    m = _STRING.match(self.text, i)
                    assert m is not None
                    key = json.loads(m.group())
                    i = self._ws(m.end())
                    if self.text[i] != ":":
                        raise ValueError("expected ':'")
                    i = self._scan(self._ws(i + 1), at + pointer((key,)))
                else:
                    i = self._scan(i, at + pointer((index,)))
                    index += 1
                i = self._ws(i)
                if self.text[i] == ",":
                    i = self._ws(i + 1)
            i += 1
        else:
            m = (_STRING if ch == '"' else _SCALAR).match(self.text, i)
            if m is None:
                raise ValueError("not a JSON value")
            i = m.end()
        self.values[at] = (start, i)
        return i

    def _ws(self, i: int) -> int:
        return _WS.match(self.text, i).end()  # type: ignore[union-attr]

    def position(self, offset: int) -> tuple[int, int]:
        line = bisect.bisect_right(self._lines, offset)
        return line, offset - self._lines[line - 1] + 1

    def span(self, at: str) -> Span:
        """Span of the value at pointer `at`, or of its nearest enclosing value."""
        while at not in self.values and at:
            at = at.rsplit("/", 1)[0]
        start, end = self.values.get(at, (0, 0))
        (line, col), (eline, ecol) = self.position(start), self.position(max(start + 1, end))
        return Span(self.file, line, col, eline, ecol)


# ---- in --------------------------------------------------------------------------
_KINDS: dict[str, type[ir.Node]] = {}
for _cls in vars(ir).values():
    if isinstance(_cls, type) and issubclass(_cls, ir.Node) and "kind" in _cls.model_fields:
        _KINDS[str(_cls.model_fields["kind"].default)] = _cls


def _load_json(text: str, file: str) -> Any:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise SchemaError(Diagnostic("E070", f"not valid JSON: {e.msg}", Span.point(file, e.lineno, e.colno),
                                     "a JSON spec is what `compodsl` writes with spec_to_json")) from None
    except RecursionError:
        raise SchemaError(Diagnostic("E070", "JSON nested too deeply", Span.point(file, 1, 1), None)) from None
    if _depth(data) > MAX_JSON_DEPTH:
        raise SchemaError(Diagnostic("E070", f"JSON nested more than {MAX_JSON_DEPTH} deep", Span.point(file, 1, 1),
                                     "flatten the spec or name parts of it with `let`"))
    return data


def _depth(data: Any) -> int:
    deepest, stack = 0, [(data, 1)]
    while stack:
        v, d = stack.pop()
        deepest = max(deepest, d)
        if d > MAX_JSON_DEPTH:
            break
        if isinstance(v, dict):
            stack.extend((x, d + 1) for x in v.values())
        elif isinstance(v, list):
            stack.extend((x, d + 1) for x in v)
    return deepest


def _clean_loc(data: Any, loc: tuple[Any, ...]) -> tuple[tuple[str | int, ...], Any]:
    """A pydantic error location without union tags, and the value found there."""
    out: list[str | int] = []
    cur = data
    for part in loc:
        if isinstance(cur, dict) and isinstance(part, str) and part in cur:
            out.append(part)
            cur = cur[part]
        elif isinstance(cur, list) and isinstance(part, int) and 0 <= part < len(cur):
            out.append(part)
            cur = cur[part]
        elif isinstance(cur, dict) and cur.get("kind") == part:
            continue  # the discriminator tag pydantic adds
        elif isinstance(cur, dict):
            out.append(part)  # a missing field
            cur = None
            break
        else:
            break  # a scalar: the rest names union members (int, float)
    return tuple(out), cur


def _found(v: Any) -> str:
    text = json.dumps(v) if not isinstance(v, (dict, list)) else ("an object" if isinstance(v, dict) else "a list")
    return text if len(text) <= 40 else text[:37] + "..."


def _validation_diagnostics(err: ValidationError, data: Any, where: JsonText) -> list[Diagnostic]:
    grouped: dict[tuple[str | int, ...], list[tuple[dict[str, Any], Any]]] = {}
    for raw in err.errors():
        path, found = _clean_loc(data, tuple(raw["loc"]))
        grouped.setdefault(path, []).append((dict(raw), found))
    out = []
    for path, errs in grouped.items():
        e, found = errs[0]
        t = e["type"]
        at = pointer(path)
        if t == "missing":
            parent, name = at.rsplit("/", 1)
            owner = _owner(data, path[:-1])
            out.append(Diagnostic("E071", f"{parent or '/'}: missing required field `{name}`{owner}",
                                  where.span(parent), f"add \"{name}\": ..."))
        elif t == "extra_forbidden":
            parent, name = at.rsplit("/", 1)
            cls = _model_at(data, path[:-1])
            known = [f for f in cls.model_fields if f != "span"] if cls else []
            out.append(Diagnostic("E072", f"{at}: unknown field `{name}`{_owner(data, path[:-1])}", where.span(at),
                                  did_you_mean(name, known) or (f"its fields: {', '.join(known)}" if known else None)))
        elif t == "literal_error" and path and path[-1] == "kind":
            out.append(Diagnostic("E073", f"{at}: unknown kind {_found(found)} here", where.span(at),
                                  f"expected {e.get('ctx', {}).get('expected', 'another kind')}"))
        elif t.startswith("union_tag"):
            expected = sorted(str(x).strip("' ") for x in str(e.get("ctx", {}).get("expected_tags", "")).split(","))
            tag = found.get("kind") if isinstance(found, dict) else None
            message = f"{at}: unknown kind `{tag}`" if tag is not None else f"{at}: object has no `kind`"
            hint = did_you_mean(str(tag), expected) if tag is not None else None
            out.append(Diagnostic("E073", message, where.span(at), hint or f"expected one of: {', '.join(expected)}"))
        else:
            msgs = []
            for x, _ in errs:
                m = str(x["msg"])
                if m not in msgs:
                    msgs.append(m)
            out.append(Diagnostic("E074", f"{at}: {' or '.join(msgs)}, found {_found(found)}", where.span(at), None))
    return out


def _model_at(data: Any, path: tuple[str | int, ...]) -> type[ir.Node] | None:
    cur = data
    for p in path:
        try:
            cur = cur[p]
        except (KeyError, IndexError, TypeError):
            return None
    if isinstance(cur, dict):
        return _KINDS.get(str(cur.get("kind", "spec" if not path else "")))
    return None


def _owner(data: Any, path: tuple[str | int, ...]) -> str:
    cls = _model_at(data, path)
    return f" of `{cls.model_fields['kind'].default}`" if cls is not None else ""


def validate_json(text: str, file: str) -> tuple[ir.Spec, JsonText]:
    """JSON text -> IR validated by the IR models, plus the value positions."""
    data = _load_json(text, file)
    where = JsonText(text, file)
    if not isinstance(data, dict):
        raise SchemaError(Diagnostic("E074", f"/: a spec is a JSON object, found {_found(data)}",
                                     where.span(""), "write {\"kind\": \"spec\", \"version\": 1, \"decls\": [...]}"))
    try:
        spec = ir.Spec.model_validate(data)
    except ValidationError as err:
        raise SchemaError(_validation_diagnostics(err, data, where)) from None
    from compodsl.formatter import print_problems

    problems = [Diagnostic("E075", f"{pointer(path)}: {message}", where.span(pointer(path)),
                           "the IR must be writable as compodsl text")
                for path, message in print_problems(spec)]
    if problems:
        raise SchemaError(problems)
    spec = _with_spans(spec, (), where)
    return spec.model_copy(update={"file": file, "library": {}}), where


def _with_spans(node: Any, path: tuple[str | int, ...], where: JsonText) -> Any:
    """The same IR with every node's span at its JSON value."""
    update: dict[str, Any] = {"span": where.span(pointer(path))}
    for name in type(node).model_fields:
        v = getattr(node, name)
        if isinstance(v, ir.Node) and name != "library":
            update[name] = _with_spans(v, path + (name,), where)
        elif isinstance(v, tuple) and any(isinstance(x, ir.Node) for x in v):
            update[name] = tuple(_with_spans(x, path + (name, i), where) if isinstance(x, ir.Node) else x
                                 for i, x in enumerate(v))
    return node.model_copy(update=update)


def json_source_file(text: str, file: str) -> ast.SourceFile:
    """A JSON spec as the surface AST of its DSL text, every node's span at
    its JSON value: the `.compo` front end (imports, names, kinds) then runs
    on it unchanged and reports at JSON lines. Raises SchemaError."""
    return _source_of(*validate_json(text, file))


def _source_of(spec: ir.Spec, where: JsonText) -> ast.SourceFile:
    from compodsl.formatter import format_spec_lines, spec_to_ast
    from compodsl.parser import parse_source

    dsl, ranges = format_spec_lines(spec)
    decl_spans = [where.span(pointer(("decls", i))) for i in range(len(spec.decls))]
    try:  # what the printed text parses to is what the tree below stands for
        parse_source(dsl, where.file)
    except CompoError as e:  # a name the grammar reads as a keyword, and the like
        raise SchemaError([_unwritable(d, ranges, decl_spans, where) for d in e.diagnostics]) from None
    src = spec_to_ast(spec)  # every node at its JSON value (`validate_json` set the spans)
    return ast.SourceFile(where.span(""), src.version, src.decls, ())


def _unwritable(d: Diagnostic, ranges: list[tuple[int, int]], spans: list[Span], where: JsonText) -> Diagnostic:
    i = _decl_at(d.span.line if d.span else 0, ranges)
    at = pointer(("decls", i)) if i is not None else ""
    return Diagnostic("E075", f"{at or '/'}: this declaration does not read back as compodsl text ({d.message})",
                      spans[i] if i is not None else where.span(""), "rename what the grammar reads as a keyword")


def _decl_at(line: int, ranges: list[tuple[int, int]]) -> int | None:
    for i, (first, last) in enumerate(ranges):
        if first <= line <= last:
            return i
    return None


def spec_from_json(text: str, filename: str = "<json>") -> ir.Spec:
    """Validate a JSON spec and run a `.compo` file's checks on it (imports
    are not followed, as with `compodsl.parse`; `compodsl.load` follows
    them). Raises SchemaError or ResolveError; messages start with the JSON
    pointer of the value, spans are its position in `text`."""
    from compodsl.resolve import resolve_source

    spec, where = validate_json(text, filename)
    src = _source_of(spec, where)
    starts = {where.position(start): at for at, (start, _) in where.values.items()}  # no two values share a start
    try:
        resolve_source(src)
    except CompoError as e:
        raise ResolveError([_at_pointer(d, starts, where) for d in e.diagnostics]) from None
    return spec


def _at_pointer(d: Diagnostic, starts: dict[tuple[int, int], str], where: JsonText) -> Diagnostic:
    """Prefix the declaration's pointer; where the message quotes a name that
    appears as a string inside that declaration, point at that string."""
    at = starts.get((d.span.line, d.span.column)) if d.span else None
    if at is None:
        return d
    span = d.span
    for name in re.findall(r"`([A-Za-z_][\w.]*)`", d.message):
        hit = _string_under(where, at, name)
        if hit is not None and (not hit.endswith("/name") or d.code in ("E202", "E102", "E207")):
            at, span = hit, where.span(hit)
            break
    else:
        if at + "/value" in where.values and d.code == "E204":  # a parameter's value is wrong
            at, span = at + "/value", where.span(at + "/value")
    return dataclasses.replace(d, message=f"{at}: {d.message}", span=span)


def _string_under(where: JsonText, at: str, name: str) -> str | None:
    for p, (start, end) in where.values.items():
        if p.startswith(at + "/") and where.text[start] == '"':
            try:
                value = json.loads(where.text[start:end])
            except ValueError:
                continue
            if value == name or (isinstance(value, str) and value.startswith(name + ".")):
                return p
    return None
