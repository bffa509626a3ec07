"""Stage 1, parse: source text -> surface AST (`compodsl.ast.SourceFile`).

The grammar lives in `grammar/compodsl.lark` (shipped inside the wheel). The
AST is built by one lark `Transformer` run inline with the LALR parser, so no
intermediate parse tree is made. Syntax errors become `SyntaxCompoError`s.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any, cast

from lark import Lark, Token, Transformer
from lark.exceptions import UnexpectedInput
from lark.lexer import ContextualLexer, LexerState, PatternStr

from compodsl import ast
from compodsl.errors import Diagnostic, SyntaxCompoError
from compodsl.spans import Span
from compodsl.syntax_errors import SyntaxLimit, parse_recovering, shifts_on

MAX_FILE_BYTES = 2_000_000
MAX_NESTING = 48
MAX_EXPR_OPERATORS = 200
SUPPORTED_VERSIONS = (1,)


def grammar_text() -> str:
    """The grammar: from the installed package, else from the source tree."""
    packaged = resources.files("compodsl") / "grammar" / "compodsl.lark"
    if packaged.is_file():
        return packaged.read_text(encoding="utf-8")
    source = Path(__file__).resolve().parent.parent / "grammar" / "compodsl.lark"
    return source.read_text(encoding="utf-8")


# ---- lexer -----------------------------------------------------------------------
class KeywordLexer(ContextualLexer):
    """A contextual lexer that emits a keyword only where the parser takes one.

    LALR merges the states after an expression across contexts, so right after
    `observe = [a, b]` the lookahead set holds top-level keywords such as `cost`
    and a plain contextual lexer would read the next setting name `cost` as the
    keyword. Here a keyword token that the parse table would not shift (after
    its pending reductions) is retyped as a NAME when a NAME would be shifted.
    The same wrapper enforces the guards below (bracket depth, operators per
    expression) before any tree exists.
    """

    keywords: frozenset[str] = frozenset()

    def __init__(self, conf: Any, states: Any, always_accept: Any = ()) -> None:
        super().__init__(conf, states, always_accept)
        self.keywords = frozenset(
            t.name
            for t in conf.terminals
            if isinstance(t.pattern, PatternStr) and t.pattern.value.isidentifier()
        )

    def lex(self, lexer_state: LexerState, parser_state: Any) -> Iterator[Token]:
        guard = _active_guard()
        keywords = self.keywords
        for token in super().lex(lexer_state, parser_state):
            kind = token.type
            if kind in keywords:
                if not _shifts(parser_state, kind) and _shifts(parser_state, "NAME"):
                    token = Token.new_borrow_pos("NAME", token.value, token)
                elif not guard.parens and kind not in ("TRUE", "FALSE"):
                    guard.ops = 0  # a real keyword never sits inside an expression
            elif kind in _OPS:
                guard.ops += 1
                if guard.ops > MAX_EXPR_OPERATORS:
                    raise SyntaxLimit(token, "E053", f"expression has more than {MAX_EXPR_OPERATORS} operators",
                                      "split it into named parts with `let`")
            elif kind in _OPEN:
                guard.depth += 1
                if kind != "LBRACE":
                    guard.parens += 1
                if guard.depth > MAX_NESTING:
                    raise SyntaxLimit(token, "E051", f"brackets nested more than {MAX_NESTING} deep",
                                      "flatten the expression or name parts of it with `let`")
            elif kind in _CLOSE:
                guard.depth -= 1
                if kind != "RBRACE":
                    guard.parens -= 1
            elif kind == "EQUAL" and not guard.parens:
                guard.ops = 0
            yield token


# ---- guards ------------------------------------------------------------------------
# Parsing is iterative, but later stages walk expressions recursively, so
# nesting and operator chains are bounded here, in the lexer, before any tree
# exists. Operators are counted from the last `=` or keyword outside
# brackets: no expression contains one, so the count bounds every
# expression's depth (together with the bracket limit).
_OPS = frozenset({"PLUS", "MINUS", "STAR", "SLASH"})
_OPEN = frozenset({"LPAR", "LSQB", "LBRACE"})
_CLOSE = frozenset({"RPAR", "RSQB", "RBRACE"})


@dataclass
class Guard:
    """Per-parse counters; they outlive the lexer restarts of error recovery."""

    depth: int = 0  # open brackets of any kind
    parens: int = 0  # open `(` and `[`
    ops: int = 0  # operators since the last expression boundary


_GUARDS = threading.local()


def _active_guard() -> Guard:
    guard = getattr(_GUARDS, "guard", None)
    return guard if guard is not None else Guard()


def reset_guard(values: list[Any]) -> None:
    """After recovery dropped part of the stack: recount what is still open."""
    guard = _active_guard()
    guard.depth = sum(1 for v in values if isinstance(v, Token) and v.type in _OPEN)
    guard.parens = sum(1 for v in values if isinstance(v, Token) and v.type in ("LPAR", "LSQB"))
    guard.ops = 0


@contextmanager
def isolated_parse_state(file: str) -> Iterator[None]:
    """Run a nested parse (of labelled examples) without disturbing the current one."""
    saved_file, saved_guard = getattr(_BUILDER._local, "file", None), getattr(_GUARDS, "guard", None)
    _BUILDER.file, _GUARDS.guard = file, Guard()
    try:
        yield
    finally:
        _BUILDER._local.file, _GUARDS.guard = saved_file, saved_guard


def retype_keyword(token: Token, parser_state: Any, keywords: frozenset[str]) -> Token:
    """A keyword the parser would not take here reads as a name (see KeywordLexer)."""
    if token.type in keywords and not _shifts(parser_state, token.type) and _shifts(parser_state, "NAME"):
        return Token.new_borrow_pos("NAME", token.value, token)
    return token


def shifts(parser_state: Any, terminal: str) -> bool:
    return _shifts(parser_state, terminal)


def _shifts(parser_state: Any, terminal: str) -> bool:
    """Would the LALR parser shift `terminal` now, after any reductions?"""
    return shifts_on(parser_state.parse_conf.parse_table.states, parser_state.state_stack, terminal)


# ---- AST construction ------------------------------------------------------
_VALUE_TOKENS = frozenset({"NAME", "NUMBER", "STRING", "SIZE", "INT"})


@dataclass(frozen=True)
class Braced:
    """A `{ ... }` body on its way to its declaration, with the closing brace's token."""

    node: Any
    close: Token


class BuildAst(Transformer[Token, Any]):
    """Parse tree -> AST, run inline with the LALR parser (one callback per rule).

    Lark gives inline transformers no `meta`, so the parser keeps every token
    and a node's span runs from its first child's start to its last child's
    end; `_v` then drops the punctuation and keywords.
    """

    def __init__(self) -> None:
        super().__init__(visit_tokens=False)
        self._local = threading.local()

    @property
    def file(self) -> str:
        return self._local.file  # type: ignore[no-any-return]

    @file.setter
    def file(self, value: str) -> None:
        self._local.file = value

    def _span(self, c: list[Any]) -> Span:
        first = next(x for x in c if isinstance(x, (Token, ast.Node)))
        last = next(x for x in reversed(c) if isinstance(x, (Token, ast.Node)))
        if isinstance(first, Token):
            line, col = first.line, first.column
        else:
            line, col = first.span.line, first.span.column
        if isinstance(last, Token):
            eline, ecol = last.end_line, last.end_column
        else:
            eline, ecol = last.span.end_line, last.span.end_column
        return Span(self.file, line, col, eline, ecol)  # type: ignore[arg-type]

    def _tspan(self, t: Token) -> Span:
        return Span(self.file, t.line, t.column, t.end_line, t.end_column)  # type: ignore[arg-type]

    @staticmethod
    def _v(c: list[Any]) -> list[Any]:
        """Children without punctuation/keyword tokens (values and nodes stay)."""
        return [x for x in c if not isinstance(x, Token) or x.type in _VALUE_TOKENS]

    # expressions
    def number(self, c: list[Token]) -> ast.Number:
        return ast.Number(self._tspan(c[0]), str(c[0]))

    def string(self, c: list[Token]) -> ast.String:
        return ast.String(self._tspan(c[0]), _unquote(str(c[0])))

    def size(self, c: list[Token]) -> ast.Size:
        rows, cols = str(c[0]).split("x")
        return ast.Size(self._tspan(c[0]), int(rows), int(cols))

    def true(self, c: list[Token]) -> ast.Bool:
        return ast.Bool(self._tspan(c[0]), True)

    def false(self, c: list[Token]) -> ast.Bool:
        return ast.Bool(self._tspan(c[0]), False)

    def list_expr(self, c: list[Any]) -> ast.ListExpr:
        return ast.ListExpr(self._span(c), tuple(x for x in self._v(c) if x is not None))

    def range(self, c: list[Token]) -> ast.Range:
        return ast.Range(self._span(c), ast.Number(self._tspan(c[0]), str(c[0])),
                         ast.Number(self._tspan(c[2]), str(c[2])))

    def dotted(self, c: list[Token]) -> ast.Name:
        return ast.Name(self._span(c), tuple(str(t) for t in c if t.type == "NAME"))

    def kwarg(self, c: list[Any]) -> ast.KwArg:
        return ast.KwArg(self._span(c), str(c[0]), c[2])

    def call(self, c: list[Any]) -> ast.Call:
        v = self._v(c)
        args = [x for x in v[1:] if x is not None]
        return ast.Call(
            self._span(c),
            v[0],
            tuple(a for a in args if not isinstance(a, ast.KwArg)),
            tuple(a for a in args if isinstance(a, ast.KwArg)),
        )

    def _binop(op: str) -> Any:  # type: ignore[misc]
        def build(self: BuildAst, c: list[Any]) -> ast.BinOp:
            return ast.BinOp(self._span(c), op, c[0], c[2])

        return build

    add = _binop("+")
    sub = _binop("-")
    mul = _binop("*")
    div = _binop("/")

    def atom(self, c: list[Any]) -> Any:
        return c[1]  # "(" expr ")": the only atom that keeps its brackets

    def module_body(self, c: list[Any]) -> Braced:
        return Braced(c[1], c[2])  # "{" pipeline "}": keep the brace, where the declaration's span ends

    def neg(self, c: list[Any]) -> ast.Neg:
        return ast.Neg(self._span(c), c[1])

    # block statements
    def setting(self, c: list[Any]) -> ast.Setting:
        return ast.Setting(self._span(c), str(c[0]), c[2])

    def member(self, c: list[Any]) -> ast.Member:
        return ast.Member(c[0].span, c[0])

    def split_field(self, c: list[Any]) -> ast.SplitField:
        return ast.SplitField(self._span(c), str(c[0]), str(c[1]), c[3])

    # keyword-valued rules return their token, so spans stay computable
    def side(self, c: list[Token]) -> Token:
        return c[0]

    element_role = change = pattern_part = side

    def replacement(self, c: list[Token]) -> Token:
        return Token("REPLACEMENT", "with" if str(c[0]) == "with" else "without",
                     start_pos=c[0].start_pos, line=c[0].line, column=c[0].column,
                     end_line=c[1].end_line, end_column=c[1].end_column)

    def params(self, c: list[Any]) -> tuple[str, ...]:
        return tuple(str(t) for t in c if isinstance(t, Token) and t.type == "NAME")

    def world_pattern(self, c: list[Any]) -> ast.WorldPattern:
        return ast.WorldPattern(self._span(c), tuple(str(t) for t in c if str(t) != "/"))

    def holdout(self, c: list[Any]) -> ast.Holdout:
        return ast.Holdout(self._span(c), tuple(x for x in c if isinstance(x, ast.WorldPattern)))

    def train_worlds(self, c: list[Any]) -> ast.TrainWorlds:
        return ast.TrainWorlds(self._span(c), tuple(x for x in c if isinstance(x, ast.WorldPattern)))

    def layer(self, c: list[Any]) -> ast.Layer:
        rest = c[1:]
        return ast.Layer(
            self._span(c),
            str(c[0]),
            tuple(a for a in rest if not isinstance(a, ast.KwArg)),
            tuple(a for a in rest if isinstance(a, ast.KwArg)),
        )

    def pipeline(self, c: list[Any]) -> ast.Pipeline:
        return ast.Pipeline(self._span(c), tuple(x for x in c if isinstance(x, ast.Layer)))

    def arch_use(self, c: list[Any]) -> ast.ArchUse:
        return ast.ArchUse(self._span(c), c[1])

    def dov_index(self, c: list[Any]) -> ast.Name:
        return c[1]  # type: ignore[no-any-return]

    def predicate(self, c: list[Any]) -> ast.Predicate:
        change = str(c[1]) if c[1] is not None else None
        return ast.Predicate(self._span(c), c[0], change)

    def success(self, c: list[Any]) -> ast.Success:
        return ast.Success(self._span(c), tuple(x for x in c if isinstance(x, ast.Predicate)))

    def sample(self, c: list[Any]) -> ast.Sample:
        repl = None if c[4] is None else str(c[4]) == "with"
        return ast.Sample(self._span(c), c[1], c[3], repl)

    def budget(self, c: list[Any]) -> ast.Budget:
        return ast.Budget(self._span(c), str(c[1]), tuple(x for x in c if isinstance(x, ast.Setting)))

    def case(self, c: list[Any]) -> ast.Case:
        return ast.Case(self._span(c), str(c[1]), c[3])

    # declarations
    def header(self, c: list[Token]) -> Token:
        return c[1]

    def import_decl(self, c: list[Any]) -> ast.Import:
        alias = c[3] if len(c) > 3 else None
        return ast.Import(self._span(c), _unquote(str(c[1])), str(alias) if alias is not None else None)

    def let_decl(self, c: list[Any]) -> ast.Let:
        return ast.Let(self._span(c), str(c[1]), c[3])

    def element_decl(self, c: list[Any]) -> ast.Element:
        return ast.Element(self._span(c), str(c[0]), str(c[1]), c[3])

    def _named_block(self, c: list[Any]) -> tuple[Span, str, tuple[Any, ...]]:
        return self._span(c), str(c[1]), tuple(x for x in c[2:] if isinstance(x, ast.Node))

    def scene_decl(self, c: list[Any]) -> ast.Scene:
        return ast.Scene(*self._named_block(c))

    def observation_decl(self, c: list[Any]) -> ast.Observation:
        return ast.Observation(*self._named_block(c))

    def cost_decl(self, c: list[Any]) -> ast.Cost:
        return ast.Cost(*self._named_block(c))

    def dov_decl(self, c: list[Any]) -> ast.Dov:
        return ast.Dov(*self._named_block(c))

    def rule_decl(self, c: list[Any]) -> ast.Rule:
        return ast.Rule(*self._named_block(c))

    def universe_decl(self, c: list[Any]) -> ast.Universe:
        brace = next(i for i, x in enumerate(c) if isinstance(x, Token) and x.type == "LBRACE")
        dovs = tuple(x for x in c[:brace] if isinstance(x, ast.Name))
        items: tuple[Any, ...] = tuple(x for x in c[brace:] if isinstance(x, ast.Node))
        return ast.Universe(self._span(c), str(c[1]), dovs, items)

    def arch_decl(self, c: list[Any]) -> ast.Arch:
        return ast.Arch(self._span(c), str(c[1]), c[2], c[4])

    def module_decl(self, c: list[Any]) -> ast.Module:
        lpar = next(i for i, x in enumerate(c) if isinstance(x, Token) and x.type == "LPAR")
        rpar = max(i for i, x in enumerate(c) if isinstance(x, Token) and x.type == "RPAR" and i > lpar
                   and isinstance(c[i + 1], Token) and str(c[i + 1]) == "->")
        inputs: tuple[Any, ...] = tuple(x for x in c[lpar + 1:rpar] if isinstance(x, ast.Node))
        output = c[rpar + 2]
        span, body = self._body(c)
        return ast.Module(span, str(c[1]), c[2], inputs, str(output), body)

    def _body(self, c: list[Any]) -> tuple[Span, Any]:
        """The declaration's span (to the closing brace of a `{ ... }` body) and its body."""
        if isinstance(c[-1], Braced):
            return self._span([*c[:-1], c[-1].close]), c[-1].node
        return self._span(c), c[-1]  # `= arch(...)`

    def embedding_decl(self, c: list[Any]) -> ast.Embedding:
        span, body = self._body(c)
        return ast.Embedding(span, str(c[1]), c[2], body)

    def attention_decl(self, c: list[Any]) -> ast.Attention:
        return ast.Attention(self._span(c), str(c[1]), c[2], tuple(x for x in c[3:] if isinstance(x, ast.Setting)))

    def constraint_decl(self, c: list[Any]) -> ast.Constraint:
        return ast.Constraint(self._span(c), str(c[1]), c[3], c[5], c[7])

    def skill_decl(self, c: list[Any]) -> ast.Skill:
        items = tuple(x for x in c[3:] if isinstance(x, (ast.Setting, ast.Success)))
        return ast.Skill(self._span(c), str(c[1]), c[2], items)

    def tasks_decl(self, c: list[Any]) -> ast.Tasks:
        settings = tuple(x for x in c[4:] if isinstance(x, ast.Setting))
        return ast.Tasks(self._span(c), str(c[1]), c[3], settings)

    def _run(self, block: str, c: list[Any]) -> ast.Run:
        name = str(c[1]) if c[1] is not None else None
        items: tuple[Any, ...] = tuple(x for x in c[2:] if isinstance(x, ast.Node))
        return ast.Run(self._span(c), block, name, items)

    def train_decl(self, c: list[Any]) -> ast.Run:
        return self._run("train", c)

    def evaluate_decl(self, c: list[Any]) -> ast.Run:
        return self._run("evaluate", c)

    def start(self, c: list[Any]) -> tuple[Token, tuple[ast.Decl, ...]]:
        return c[0], tuple(c[1:])


_ESCAPES = {"n": "\n", "t": "\t", "r": "\r", "0": "\0", "\\": "\\", '"': '"', "'": "'"}
_ESCAPE = re.compile(r"\\(u[0-9a-fA-F]{4}|U[0-9a-fA-F]{8}|x[0-9a-fA-F]{2}|.)", re.DOTALL)


def _unescape(m: re.Match[str]) -> str:
    e = m.group(1)
    if e[0] in "uUx" and len(e) > 1:
        return chr(int(e[1:], 16))
    return _ESCAPES.get(e, "\\" + e)  # an unknown escape stays as written


def _unquote(text: str) -> str:
    """The value of a string literal. Escapes are decoded one by one, so text
    beside them keeps every non-ASCII character (`"é\\n"` is `é` + newline)."""
    body = text[1:-1]
    if "\\" not in body:
        return body
    return _ESCAPE.sub(_unescape, body)


_BUILDER = BuildAst()


@lru_cache(maxsize=1)
def lark_parser() -> Lark:
    """The LALR parser with the AST builder inline (built once per process)."""
    return Lark(
        grammar_text(),
        parser="lalr",
        lexer="contextual",
        maybe_placeholders=True,
        keep_all_tokens=True,
        transformer=_BUILDER,
        _plugins={"ContextualLexer": KeywordLexer},
    )


@lru_cache(maxsize=1)
def bare_lark_parser() -> Lark:
    """The same grammar with no transformer: lark's plain parse-tree output."""
    return Lark(grammar_text(), parser="lalr", lexer="contextual", propagate_positions=True,
                maybe_placeholders=True, _plugins={"ContextualLexer": KeywordLexer})


# ---- entry point -----------------------------------------------------------------
def parse_source(text: str, file: str = "<string>") -> ast.SourceFile:
    """Parse one file's text into its surface AST, or raise SyntaxCompoError
    listing every syntax error of the file, sorted by position."""
    if len(text.encode("utf-8", "surrogatepass")) > MAX_FILE_BYTES:
        raise SyntaxCompoError(Diagnostic(
            "E050", f"file is larger than {MAX_FILE_BYTES // 1_000_000} MB",
            Span.point(file, 1, 1), "split it into libraries and import them"))
    text = text.removeprefix("\ufeff")  # a byte-order mark some editors write is not content
    parser = lark_parser()
    _BUILDER.file = file
    _GUARDS.guard = Guard()
    try:
        try:
            # The inline BuildAst turns the tree into `start`'s (header, decls).
            header, decls = cast(tuple[Token, tuple[ast.Decl, ...]], parser.parse(text))
        except UnexpectedInput as failure:  # go on from there to find every syntax error
            _, diagnostics = parse_recovering(parser, text, file, failure)
            raise SyntaxCompoError(diagnostics or [Diagnostic("E001", "syntax error", Span.point(file, 1, 1))]) \
                from None
    except SyntaxLimit as e:
        raise SyntaxCompoError(Diagnostic(
            e.code, e.message, Span.point(file, e.token.line or 1, e.token.column or 1, len(str(e.token)) or 1),
            e.hint)) from None
    finally:
        _GUARDS.guard = None
    version = int(str(header))
    if version not in SUPPORTED_VERSIONS:
        raise SyntaxCompoError(Diagnostic(
            "E004", f"unsupported language version `compodsl {version}`",
            Span(file, header.line or 1, header.column or 1, header.end_line or 1, header.end_column or 1),
            "this compodsl reads `compodsl 1`"))
    comments = scan_comments(text)
    end = Span(file, 1, 1, max(1, text.count("\n") + 1), 1)
    return ast.SourceFile(end, version, decls, tuple(comments))


def scan_comments(text: str) -> list[ast.Comment]:
    """Comments with their positions, for the formatter (the parser drops them)."""
    out: list[ast.Comment] = []
    if "#" not in text:
        return out
    for lineno, line in enumerate(text.splitlines(), 1):
        idx = _comment_start(line)
        if idx is not None:
            out.append(ast.Comment(lineno, idx + 1, line[idx:].rstrip(), not line[:idx].strip()))
    return out


def _comment_start(line: str) -> int | None:
    in_string = False
    escaped = False
    for i, ch in enumerate(line):
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch == "#":
            return i
    return None


# ---- syntax diagnostics ---------------------------------------------------
# Recovery and messages live in `compodsl.syntax_errors`; these names stay
# importable from here.
def describe_terminal(name: str) -> str:
    from compodsl.syntax_errors import describe_terminal as describe

    return describe(lark_parser(), name)
