"""Syntax diagnostics for stage 1 (parse): every syntax error of a file, in plain words.

`parse_recovering(parser, text, file)` drives lark's interactive LALR parser
token by token. On an unexpected token it records a diagnostic, drops the
broken statement from the parser stack back to a synchronising frame (the
innermost open `{`, else the top level), skips input to a token that frame
can take (a `}`, a statement at the start of a line, `name =`, a top-level
keyword) and resumes. Unexpected characters are reported and skipped (an
unclosed string is read as the string it was meant to be). It starts where a
plain parse of the file failed, so a good file costs nothing extra; we drive
lark's interactive parser ourselves rather than through
`Lark.parse(on_error=...)` because resuming there restarts the lexer, and
recovery must push the synchronising token back. Skipping reads tokens with
the lexer of all terminals, and at most `MAX_SYNTAX_ERRORS` are reported, so
even a file of garbage is handled in linear time.

Messages come in two grades. Common mistakes are recognised from labelled
bad snippets (`MISTAKES`), the way lark's `match_examples` does it: each
snippet is parsed once and the LALR state and token of its first error
become the signature of that mistake; a real error with the same signature
gets the mistake's code, message and hint. Anything else gets a generic
"unexpected X; expected one of ..." (E001) naming what was found and the
tokens the parser could take there.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from lark import Lark, Token
from lark.exceptions import UnexpectedCharacters, UnexpectedInput, UnexpectedToken
from lark.lexer import PatternStr
from lark.parsers.lalr_analysis import Shift

from compodsl.errors import Diagnostic, did_you_mean
from compodsl.spans import Span

_OPENERS = {"LPAR": "RPAR", "LSQB": "RSQB", "LBRACE": "RBRACE"}
_CLOSERS = {v: k for k, v in _OPENERS.items()}

_TOKEN_WORDS = {
    "LBRACE": "`{`", "RBRACE": "`}`", "LPAR": "`(`", "RPAR": "`)`", "LSQB": "`[`", "RSQB": "`]`",
    "EQUAL": "`=`", "COMMA": "`,`", "DOT": "`.`", "COLON": "`:`", "SLASH": "`/`", "STAR": "`*`",
    "PLUS": "`+`", "MINUS": "`-`", "TILDE": "`~`",
    "NAME": "a name", "NUMBER": "a number", "INT": "an integer", "STRING": "a string",
    "SIZE": "a size like 3x3", "$END": "end of file",
}
MAX_SYNTAX_ERRORS = 100


class _TooManyErrors(Exception):
    """Enough is reported: stop, so a garbage file costs no more than a good one."""


class SyntaxLimit(Exception):
    """A guard tripped (nesting, expression depth): parsing stops here."""

    def __init__(self, token: Token, code: str, message: str, hint: str) -> None:
        super().__init__(message)
        self.token, self.code, self.message, self.hint = token, code, message, hint


# ---- words for tokens --------------------------------------------------------------
def describe_terminal(parser: Lark, name: str) -> str:
    if name in _TOKEN_WORDS:
        return _TOKEN_WORDS[name]
    pattern = _terminal_patterns(parser).get(name)
    return f"`{pattern}`" if pattern is not None else name.lower()


@lru_cache(maxsize=4)
def _terminal_patterns(parser: Lark) -> dict[str, str]:
    return {t.name: t.pattern.value for t in parser.terminals if isinstance(t.pattern, PatternStr)}


@lru_cache(maxsize=4)
def keyword_types(parser: Lark) -> dict[str, str]:
    """Keyword text -> its terminal name (`"train"` -> `"TRAIN"`)."""
    return {v: k for k, v in _terminal_patterns(parser).items() if v.isidentifier()}


@lru_cache(maxsize=4)
def top_level_words(parser: Lark) -> frozenset[str]:
    """Keywords that start a top-level declaration (read from the parse table,
    so a declaration added to the grammar is known here too). Seen at the
    start of a line while recovering, they end the broken statement."""
    by_type = {v: k for k, v in keyword_types(parser).items()}
    words: set[str] = set()
    for actions in parser.parse_interactive("").parser_state.parse_conf.parse_table.states.values():
        let = actions.get("LET")
        if let is not None and let[0] is Shift:
            words.update(by_type[t] for t, (kind, _) in actions.items() if kind is Shift and t in by_type)
    return frozenset(words)


def describe_token(parser: Lark, tok: Token) -> str:
    if tok.type == "$END":
        return "end of file"
    text = str(tok)
    if len(text) > 40:
        text = text[:37] + "..."
    if tok.type in keyword_types(parser).values():
        return f"keyword `{text}`"
    if tok.type == "STRING":
        return f"string {text}"
    return f"`{text}`"


def expected_words(parser: Lark, expected: set[str] | frozenset[str]) -> list[str]:
    words = {describe_terminal(parser, t) for t in expected if t != "$END" or len(expected) == 1}
    return sorted(words, key=lambda w: (not w[0].isalpha(), w))


def expected_text(words: list[str]) -> str:
    if not words:
        return ""
    if len(words) > 6:
        return "; expected one of " + ", ".join(words[:6]) + ", ..."
    return "; expected " + (words[0] if len(words) == 1 else "one of " + ", ".join(words))


# ---- labelled common mistakes ---------------------------------------------------------
@dataclass(frozen=True)
class Mistake:
    """A common mistake: its code, words, and bad snippets that exhibit it.

    `message` and `hint` may use {found} (the offending token), {prev} (the
    token before it), {name} (the declaration's name) and {expected}. `at`
    lists the tokens (by text, or by terminal name) an example's first error
    must be at: an example that fails elsewhere would teach a wrong
    signature, so it is left out (and `tests/diagnostics` flags it).
    """

    code: str
    message: str
    hint: str
    examples: tuple[str, ...]
    at: tuple[str, ...] | None = None  # None: any token

    def fails_at(self, tok: Token) -> bool:
        return self.at is None or tok.type in self.at or str(tok) in self.at


def _blocks(item: str) -> tuple[str, ...]:
    """`item` placed in every kind of block that holds settings."""
    return (
        f"scene s {{ {item} }}", f"dov d {{ {item} }}", f"universe u = d {{ {item} }}",
        f"train {{ {item} }}", f"evaluate {{ {item} }}", f"train {{ budget q {{ {item} }} }}",
        f"rule r {{ {item} }}", f"attention a {{ {item} }}", f"skill k {{ {item} }}",
        f"tasks t = [a] {{ {item} }}", f"skill k(x) {{ {item} }}", f"attention a[d] {{ {item} }}",
        f"train t {{ {item} }}",
    )


_VALUES = ("1", "1.5", "-1", '"s"', "a", "a.b", "f(1)", "f()", "[1]", "1..2", "3x3", "true", "1 + 2", "(1)")

MISTAKES: tuple[Mistake, ...] = (
    Mistake("E011", "`:` after `{prev}`: settings and arguments are written `name = value`",
            "write `{prev} = ...`",
            (*_blocks("horizon: 100"), *_blocks("a = 1 horizon: 100"), "scene s { a b: 1 }", "dov d { a b: 1 }",
             "let x: 1", "let x = f(a: 1)", "let x = f(1, a: 1)", "element e = block(size: 1)",
             "module m(x) -> y { dense 8 rate: 1 }", "observation o { intrinsic q: 1 }",
             "cost c { extrinsic q: 1 }"), at=(":",)),
    Mistake("E012", "`,` between statements: statements in a block are separated by spaces or new lines",
            "remove the `,`",
            tuple(s for v in _VALUES for s in _blocks(f"a = {v}, b = 1"))
            + ("scene s { a, b }", "dov d { a, b }", "observation o { intrinsic q = 1, intrinsic r = 1 }",
               "cost c { intrinsic q = 1, extrinsic r = 1 }"), at=(",",)),
    Mistake("E013", "{found} is Python, not compodsl: specs declare things, they define no functions",
            "declare an architecture with `arch name(inputs) { layer -> layer }`, "
            "a value with `let name = ...`, or a skill with `skill name { success ... }`",
            ()),  # recognised by its words (`_PYTHON_WORDS`) at the start of a line, in any state
    Mistake("E014", "module `{name}` has no input list after its name, found {found}",
            "list its inputs in parentheses: `module name[dov](z, obs.intrinsic) -> output { ... }`",
            tuple(f"module x{index} {rest}" for index in ("", "[robot]", "[a.b]")
                  for rest in ("-> z { dense 8 }", "-> z = n", "{ dense 8 }", "= n", "z -> y { dense 8 }")),
            at=("->", "{", "=", "NAME")),
    Mistake("E016", "world names separate the values of their dovs with `/`, found {found}",
            "write one value per dov joined by `/`, e.g. `holdout arm4/black`",
            ("universe u = a * b { holdout arm4-black }", "universe u = a * b { holdout arm4/x-black }",
             "universe u = a * b { train arm4-black }", "universe u = a * b { holdout arm4.black }",
             "universe u = a * b { holdout arm4/b, a-b }",
             "universe u = a * b { train arm4/b, a-b }", "universe u = a * b { holdout arm4_x/a.b }",
             "universe u = a * b { holdout *-b }"), at=("-", ".")),
    Mistake("E020", "`==` is not an operator: a setting is written `name = value`",
            "write a single `=`",
            (*_blocks("a == 1"), *_blocks("b = 2 a == 1"), "let a == 1", "element e == block()",
             "let a = f(b == 1)", "element e = block(size == 1)",
             "observation o { intrinsic q == 1 }"), at=("=",)),
    Mistake("E024", "module `{name}` does not name its output: expected `->` after its inputs, found {found}",
            "write `-> output` after the inputs: `module name[dov](inputs) -> output { ... }`",
            tuple(f"module m{index}{inputs} {rest}" for index in ("", "[d]", "[a.b]")
                  for inputs in ("()", "(x)", "(x, y)", "(x.a, f(y), z)")
                  for rest in ("{ dense 8 }", "= a", "z { dense 8 }", "z = a")),
            at=("{", "=", "NAME")),
    Mistake("E027", "missing `=` after `{prev}`, found {found}",
            "a declaration is written `let name = value` or `element name = kind(...)`",
            ("let x 1", "element e block()", "robot r planar_arm()", "camera c camera()", "let x [1]",
             "let x f()", "let x \"s\"")),
    Mistake("E028", "expected a value after `{prev}`, found {found}",
            "write a value after `{prev}`",
            (*_blocks("a = }"), "let x =",
             "let x = f(a = )", "let x = [1, , 2]", "let x = f(1, , 2)", "let x = 1 +", "let x = 1 + }",
             "element e =", "let x = (1 + )"), at=("}", ")", "]", ",", "$END")),
)


MISTAKES += (
    Mistake("E029", "unexpected `=` after `{prev}`: the statement before it has no value",
            "give it a value (`name = value`), or remove the stray `=`",
            (*_blocks("a = b = 1"), *_blocks("a = b.c = 1"), "let x = b = 1", "let x = f(a = b = 1)"),
            at=("=",)),
)
MISTAKES_BY_CODE = {m.code: m for m in MISTAKES}
_PYTHON_WORDS = frozenset({"def", "class", "return", "from", "function", "fn", "lambda", "if", "for", "while"})


@lru_cache(maxsize=4)
def mistake_signatures(parser: Lark) -> dict[tuple[int, str], Mistake]:
    """(LALR state, token type) of each labelled snippet's first error -> mistake.

    Computed once per parser by parsing the snippets (with a version header);
    state numbers are only stable within one process, hence not stored. A
    signature two labels share keeps the first: list specific mistakes first.
    """
    table: dict[tuple[int, str], Mistake] = {}
    for mistake, _example, state, tok in example_errors(parser):
        if tok is not None and mistake.fails_at(tok):
            table.setdefault((state, tok.type), mistake)
    return table


def example_errors(parser: Lark) -> list[tuple[Mistake, str, int, Token | None]]:
    """Each labelled example with the LALR state and token of its first error."""
    from compodsl.parser import isolated_parse_state

    out = []
    with isolated_parse_state("<example>"):
        for mistake in MISTAKES:
            for example in mistake.examples:
                state, tok = _first_error(parser, "compodsl 1\n" + example)
                out.append((mistake, example, state, tok))
    return out


def _first_error(parser: Lark, text: str) -> tuple[int, Token | None]:
    """Where the first error is, reached the way `Recovery.run` reaches it."""
    from compodsl.parser import reset_guard

    reset_guard([])
    ip = parser.parse_interactive(text)
    ps = ip.parser_state
    lexer = ip.lexer_thread.lex(ps)
    try:
        while True:
            try:
                tok = next(lexer)
            except StopIteration:
                break
            except UnexpectedToken as e:  # refused by the contextual lexer: let the parser refuse it
                tok = e.token
            ps.feed_token(tok)
        ps.feed_token(Token("$END", ""), True)
    except UnexpectedToken as e:
        return ps.position, e.token
    except (UnexpectedCharacters, SyntaxLimit):
        pass
    return ps.position, None


def _fill(template: str, values: dict[str, str]) -> str:
    for key, value in values.items():
        template = template.replace("{" + key + "}", value)
    return template


# ---- recovery --------------------------------------------------------------------
class _Tokens:
    """The lexer's tokens with push-back, skipping unexpected characters.

    An unexpected character is reported (a run of them once) and skipped,
    so the scan never stops at one. Pushed-back tokens are re-typed against
    the parser state they are finally read in (keywords are context words).
    """

    def __init__(self, ip: Any, recovering: Recovery) -> None:
        self.thread = ip.lexer_thread
        self.ps = ip.parser_state
        self.rec = recovering
        self.pending: list[Token] = []
        self._inner: Iterator[Token] | None = None

    def __iter__(self) -> Iterator[Token]:
        return self

    def rewind(self, line_start: int, line: int) -> None:
        """Lex again from the start of `line` (at text offset `line_start`)."""
        self.pending.clear()
        self._inner = None
        counter = self.thread.state.line_ctr
        counter.char_pos = counter.line_start_pos = line_start
        counter.line, counter.column = line, 1

    def push_back(self, *tokens: Token) -> None:
        self.pending[:0] = tokens

    def at_line_start(self, tok: Token) -> bool:
        """Is `tok` the first token on its line? (Statements usually start lines.)"""
        return tok.start_pos is not None and tok.line is not None and \
            self.rec.lines.first_char(tok.line) == tok.start_pos

    def __next__(self) -> Token:
        if self.pending:
            return self.rec.retype(self.pending.pop(0), self.ps)
        return self._lex()

    def skim(self) -> Token | None:
        """The next token for recovery to look at, None at the end. Read with
        the lexer of all terminals: the parser state is of no use while
        skipping, and the contextual lexer would raise on most tokens."""
        if self.pending:
            return self.pending.pop(0)
        self._inner = None
        root = self.thread.lexer.root_lexer
        while True:
            try:
                return root.next_token(self.thread.state, self.ps)  # type: ignore[no-any-return]
            except EOFError:
                return None
            except UnexpectedCharacters as e:
                if self.skip_bad_characters(e):
                    return self.pending.pop(0)

    def _lex(self) -> Token:
        while True:
            if self._inner is None:
                self._inner = self.thread.lex(self.ps)
            try:
                return next(self._inner)
            except StopIteration:
                self._inner = None
                raise
            except UnexpectedToken as e:
                # The contextual lexer read a token this state cannot take; the
                # parser will refuse it in turn and recovery starts there.
                self._inner = None
                return e.token  # type: ignore[no-any-return]
            except UnexpectedCharacters as e:
                self._inner = None
                if self.skip_bad_characters(e):
                    return self.pending.pop(0)

    def skip_bad_characters(self, e: UnexpectedCharacters) -> bool:
        """Report and step over bad characters; True when they stand for a
        token (an unclosed string), which is then pending."""
        skip, stands_for = self.rec.bad_character(e)
        state = self.thread.state
        pos = state.line_ctr.char_pos
        if e.pos_in_stream is None or pos == e.pos_in_stream:
            state.line_ctr.feed(state.text.text[pos:pos + skip])
        if stands_for is None:
            return False
        self.pending.insert(0, stands_for)
        return True


class _Lines:
    """Where each line starts and where its first non-blank character is,
    computed once, so recovery costs no more per error on long lines."""

    def __init__(self, text: str) -> None:
        self.starts = [0] + [m.end() for m in re.finditer("\n", text)]
        self.text = text
        self._first: dict[int, int] = {}

    def start(self, line: int) -> int:
        return self.starts[min(max(line, 1), len(self.starts)) - 1]

    def first_char(self, line: int) -> int:
        found = self._first.get(line)
        if found is None:
            found = self._first[line] = self._first_char(line)
        return found

    def _first_char(self, line: int) -> int:
        start = self.start(line)
        end = self.starts[line] - 1 if line < len(self.starts) else len(self.text)
        chunk = self.text[start:end]
        return start + len(chunk) - len(chunk.lstrip())


class Recovery:
    """One file's error-recovering parse; collects its syntax diagnostics."""

    def __init__(self, parser: Lark, text: str, file: str) -> None:
        self.parser, self.text, self.file = parser, text, file
        self.lines = _Lines(text)
        self.diagnostics: list[Diagnostic] = []
        self.keywords = keyword_types(parser)
        self.keyword_types = frozenset(self.keywords.values())
        self.top_words = top_level_words(parser)
        self._last_error_line = 0
        self._shifted_since_error = 99
        self._last_error_key: tuple[Any, ...] | None = None

    # -- the loop --
    def run(self, failure: UnexpectedInput | None = None) -> Any:
        """The parse result (None when the parse could not be completed).

        Given the `failure` of a plain parse of the same text, recovery goes
        on from where that parse stopped instead of starting again."""
        ip = getattr(failure, "interactive_parser", None)
        if ip is None:
            failure, ip = None, self.parser.parse_interactive(self.text)
        ps = ip.parser_state
        tokens = _Tokens(ip, self)
        last: Token | None = None
        if isinstance(failure, UnexpectedCharacters):
            tokens.skip_bad_characters(failure)
        elif isinstance(failure, UnexpectedToken):
            if failure.token.type == "$END":
                self.report(self.at_end(failure, ps))
                return None
            last = failure.token
            try:  # refused by the lexer (before reductions) or by the parser: let the parser refuse it
                ps.feed_token(failure.token)
            except UnexpectedToken as e:
                self.unexpected(e, ps, tokens)
        for tok in tokens:
            last = tok
            try:
                ps.feed_token(tok)
                self._shifted_since_error += 1
            except UnexpectedToken as e:
                self.unexpected(e, ps, tokens)
        end = Token("$END", "", 0, 1, 1) if last is None else \
            Token("$END", "", last.end_pos, last.end_line, last.end_column, last.end_line, last.end_column, last.end_pos)
        try:
            return ps.feed_token(end, True)
        except UnexpectedToken as e:
            self.report(self.at_end(e, ps))
            return None

    def retype(self, tok: Token, ps: Any) -> Token:
        from compodsl.parser import retype_keyword

        kind = self.keywords.get(str(tok)) if tok.type == "NAME" or tok.type in self.keyword_types else None
        if kind is not None and tok.type != kind:
            tok = Token.new_borrow_pos(kind, str(tok), tok)
        return retype_keyword(tok, ps, self.keyword_types)

    def report(self, d: Diagnostic) -> None:
        self.diagnostics.append(d)
        if len(self.diagnostics) >= MAX_SYNTAX_ERRORS:
            self.diagnostics.append(Diagnostic(
                "E055", f"{MAX_SYNTAX_ERRORS} syntax errors; the rest of the file is not checked",
                d.span, "fix these first (is this a compodsl file?)"))
            raise _TooManyErrors()

    # -- characters --
    def bad_character(self, e: UnexpectedCharacters) -> tuple[int, Token | None]:
        """Report characters no token starts with; how many to skip, and the
        token they stand for, if any.

        A run of them is one diagnostic. An unclosed or single-quoted string
        is read as the string it was meant to be, so parsing goes on as if it
        were written right."""
        pos: int = e.pos_in_stream or 0
        text = self.text
        line, column = max(1, e.line or 1), max(1, e.column or 1)
        self._last_error_line, self._shifted_since_error = line, 0
        ch = text[pos] if pos < len(text) else "?"
        end = text.find("\n", pos)
        rest = text[pos:end if end >= 0 else len(text)]
        if ch == '"':
            self.report(Diagnostic("E022", "string is not closed on its line",
                                   Span(self.file, line, column, line, column + max(1, len(rest))),
                                   "add the closing `\"` (strings cannot span lines)"))
            width = max(1, len(rest.rstrip()))
            return width, self._string_token(rest[:width] + '"', pos, line, column, width)
        if ch == "'":
            close = rest.find("'", 1)
            width = close + 1 if close > 0 else 1
            self.report(Diagnostic("E023", "strings are written in double quotes, found `'`",
                                   Span(self.file, line, column, line, column + width),
                                   "write \"...\" instead of '...'"))
            if close > 0:
                body = rest[1:close].replace("\\", "\\\\").replace('"', '\\"')
                return width, self._string_token(f'"{body}"', pos, line, column, width)
            return width, None
        if ch == ";":
            self.report(Diagnostic("E021", "`;` ends nothing in compodsl: statements are separated by "
                                   "spaces or new lines", Span.point(self.file, line, column), "remove the `;`"))
            return 1, None
        width = 1
        while width < len(rest) and _cannot_start_token(rest[width]):
            width += 1
        run = rest[:width] if ch != "\n" else ch
        shown = "".join(c if c.isprintable() else repr(c)[1:-1] for c in run)
        what = f"character `{shown}`" if width == 1 else f"characters `{shown}`"
        invisible = not all(c.isprintable() for c in run)
        self.report(Diagnostic("E002", f"unexpected {what}", Span(self.file, line, column, line, column + width),
                               "remove this invisible character" if invisible else "remove it"))
        return width, None

    @staticmethod
    def _string_token(value: str, pos: int, line: int, column: int, width: int) -> Token:
        return Token("STRING", value, pos, line, column, line, column + width, pos + width)

    # -- tokens --
    def unexpected(self, e: UnexpectedToken, ps: Any, tokens: _Tokens) -> None:
        tok = e.token
        if self.unclosed_block(tok, ps, tokens):
            return
        quiet = tok.line == self._last_error_line and self._shifted_since_error < 3
        if not quiet:
            self.report(self.describe(e, ps, tokens))
            self._last_error_line = tok.line or 0
        fresh = self.resynchronise(tok, ps, tokens)
        # Errors right after resuming mid-statement are likely echoes of this
        # one; after a fresh statement they are real.
        self._shifted_since_error = 99 if fresh else 0

    def unclosed_block(self, tok: Token, ps: Any, tokens: _Tokens) -> bool:
        """An error on a later line that starts, at column 1, with a top-level
        keyword means a `{` was left open: say so, close it, and parse that
        line again as a new declaration."""
        values = ps.value_stack
        brace = self.brace_index(values)
        if brace is None or tok.start_pos is None or tok.line is None:
            return False
        opener = values[brace]
        start = self.lines.start(tok.line)
        first = _leading_word(self.text, start)
        if opener.line >= tok.line or first not in self.top_words:
            return False
        self.report_unclosed(opener, tok.line, first)
        self._shifted_since_error = 99  # that line is read again from its start: its errors are real
        frame = self._top(ps, below=brace)
        del ps.state_stack[frame + 1:]
        del values[frame:]
        from compodsl.parser import reset_guard

        reset_guard(values)
        tokens.rewind(start, tok.line)
        return True

    def describe(self, e: UnexpectedToken, ps: Any, tokens: _Tokens) -> Diagnostic:
        """The diagnostic of one unexpected token: a labelled mistake, else generic."""
        tok = e.token
        span = self.token_span(tok)
        found = describe_token(self.parser, tok)
        values = ps.value_stack
        prev = next((v for v in reversed(values) if isinstance(v, Token)), None)
        prev_text = str(prev) if prev is not None else ""
        expected = expected_words(self.parser, set(e.expected))
        if "LET" in e.expected:
            expected = ["the start of a declaration (`let`, `element`, `robot`, `dov`, `universe`, `module`, ...)"]
        if len(ps.state_stack) == 1:
            return Diagnostic("E010", "the file does not start with the version header `compodsl 1`"
                              + (f" (found {found})" if tok.type != "$END" else ""),
                              span, "make `compodsl 1` the first line of the file")
        if tok.type == "NAME" and str(tok) in _PYTHON_WORDS and tokens.at_line_start(tok):
            mistake: Mistake | None = MISTAKES_BY_CODE["E013"]
        else:
            mistake = mistake_signatures(self.parser).get((ps.position, tok.type))
        if mistake is not None:
            frame = self.top_frame(ps)
            named = values[frame + 1] if frame is not None and len(values) > frame + 1 else None
            fmt = {"found": found, "prev": prev_text, "expected": ", ".join(expected),
                   "name": str(named) if isinstance(named, Token) else "?"}
            return Diagnostic(mistake.code, _fill(mistake.message, fmt), span, _fill(mistake.hint, fmt))
        if tok.type in _CLOSERS:
            opener = self.open_bracket(values, kinds=tuple(_OPENERS))
            if opener is None:
                return Diagnostic("E025", f"`{tok}` closes nothing: no bracket is open here", span,
                                  "remove it, or add the opening bracket it belongs to")
            if _OPENERS[opener.type] != tok.type:
                return Diagnostic("E026", f"`{tok}` does not match the `{opener}` opened at line "
                                  f"{opener.line}, column {opener.column}", span,
                                  f"close it with `{_closer_text(opener.type)}`")
        if tok.type == "STRING" and "NAME" in e.expected:
            return Diagnostic("E018", f"found string {tok} where a name is expected", span,
                              f"names are written without quotes: `{_unquoted_name(str(tok))}`")
        if tok.type == "NAME" and "STRING" in e.expected and prev is not None and prev.type == "IMPORT":
            return Diagnostic("E019", "an import path is a string", span,
                              f"write `import \"{tok}.compo\"`")
        hint = None
        opener = self.open_bracket(values, kinds=tuple(_OPENERS))
        if opener is not None and opener.line != tok.line and _OPENERS[opener.type] in e.expected:
            hint = (f"is the `{opener}` at line {opener.line}, column {opener.column} "
                    f"missing its `{_closer_text(opener.type)}`?")
        if hint is None and tok.type == "NAME":
            words = [w for w, t in self.keywords.items() if t in e.expected]
            hint = did_you_mean(str(tok), words)
        return Diagnostic("E001", f"unexpected {found}" + expected_text(expected), span, hint)

    def at_end(self, e: UnexpectedToken, ps: Any) -> Diagnostic:
        last_line = self.text.rstrip().split("\n")
        span = Span.point(self.file, len(last_line), len(last_line[-1]) + 1)
        if len(ps.state_stack) == 1:
            return Diagnostic("E010", "the file does not start with the version header `compodsl 1`",
                              Span.point(self.file, 1, 1), "make `compodsl 1` the first line of the file")
        opener = self.open_bracket(ps.value_stack, kinds=tuple(_OPENERS))
        if opener is not None:
            return Diagnostic("E015", f"`{opener}` opened at line {opener.line}, column {opener.column} is never "
                              "closed", self.token_span(opener),
                              f"add `{_closer_text(opener.type)}` where it should end")
        expected = expected_words(self.parser, set(e.expected))
        return Diagnostic("E003", "unexpected end of file" + expected_text(expected), span,
                          "the last statement is incomplete")

    def token_span(self, tok: Token) -> Span:
        line, column = max(1, tok.line or 1), max(1, tok.column or 1)
        if tok.type == "$END":
            last = self.text.rstrip().split("\n")
            return Span.point(self.file, len(last), len(last[-1]) + 1)
        width = max(1, len(str(tok).split("\n", 1)[0]))
        return Span(self.file, line, column, line, column + width)

    @staticmethod
    def open_bracket(values: list[Any], kinds: tuple[str, ...]) -> Token | None:
        """The innermost bracket of `kinds` still open on the parser stack."""
        i = _open_index(values, kinds)
        return values[i] if i is not None else None

    # -- resynchronisation --
    def resynchronise(self, tok: Token, ps: Any, tokens: _Tokens) -> bool:
        """Drop the broken statement and skip to where parsing can go on;
        True when parsing resumes at the start of a fresh statement.

        Every call consumes the error token or changes the parser state, so
        recovery always makes progress.
        """
        fresh = self._resynchronise(tok, ps, tokens)
        return fresh and not (tokens.pending[:1] == [tok] and not tokens.at_line_start(tok))

    def _resynchronise(self, tok: Token, ps: Any, tokens: _Tokens) -> bool:
        from compodsl.parser import reset_guard, shifts

        states, values = ps.state_stack, ps.value_stack
        key = (tok.start_pos, tok.type, len(states))
        reuse = key != self._last_error_key  # the same token failing twice is skipped
        self._last_error_key = key
        if len(states) == 1 or self.top_frame(ps) is None:  # no header: pretend there was one, go on
            del states[1:]
            del values[:]
            ps.feed_token(Token("COMPODSL", "compodsl", 0, 1, 1, 1, 1, 0))
            ps.feed_token(Token("INT", "1", 0, 1, 1, 1, 1, 0))
            if reuse and str(tok) in self.top_words:
                tokens.push_back(tok)
                return True
            return False
        brace = self.brace_index(values)
        keep = brace + 1 if brace is not None else self._top(ps)
        parens = sum(1 for v in values[keep:] if isinstance(v, Token) and v.type in ("LPAR", "LSQB"))
        del states[keep + 1:]
        del values[keep:]
        reset_guard(values)
        in_block = brace is not None
        braces = 0
        pending: list[Token] = [tok] if reuse else []
        while True:
            t = pending.pop(0) if pending else tokens.skim()
            if t is None or t.type == "$END":
                return True
            line_start = tokens.at_line_start(t)
            if t.type in ("LPAR", "LSQB"):
                parens += 1
            elif t.type in ("RPAR", "RSQB"):
                parens = max(0, parens - 1)
            elif t.type == "LBRACE":
                braces += 1
            elif t.type == "RBRACE":
                if braces:
                    braces -= 1
                elif in_block:
                    if shifts(ps, "RBRACE"):
                        tokens.push_back(t)
                    else:  # the block cannot end here: drop it with its `}`
                        outer = self.brace_index(values[:-1])
                        frame = outer + 1 if outer is not None else self._top(ps, below=len(values) - 1)
                        del states[frame + 1:]
                        del values[frame:]
                        reset_guard(values)
                    return True
            elif braces == 0 and line_start and (
                    str(t) in self.top_words and (not in_block or t.column == 1)
                    or not in_block and t.column == 1 and t.type not in _CLOSERS and t is not tok):
                if in_block:
                    self.report_unclosed(values[keep - 1], t.line or 0, str(t))
                    frame = self._top(ps, below=keep - 1)
                    del states[frame + 1:]
                    del values[frame:]
                    reset_guard(values)
                tokens.push_back(t)
                return True
            elif in_block and braces == 0 and (parens == 0 or line_start):
                kind = self.retype(t, ps).type
                if kind != "NAME" and line_start and shifts(ps, kind):
                    tokens.push_back(t)
                    return True
                if kind == "NAME" and shifts(ps, "NAME"):
                    nxt = tokens.skim()
                    follow = [nxt] if nxt is not None else []
                    if line_start or (nxt is not None and nxt.type == "EQUAL"):
                        tokens.push_back(t, *follow)
                        return True
                    pending.extend(follow)

    @staticmethod
    def brace_index(values: list[Any]) -> int | None:
        """Stack index of the innermost `{` still open."""
        return _open_index(values, ("LBRACE",))

    def _top(self, ps: Any, below: int | None = None) -> int:
        frame = self.top_frame(ps, below)
        return frame if frame is not None else 1

    @staticmethod
    def top_frame(ps: Any, below: int | None = None) -> int | None:
        """Stack height of the innermost top-level frame (after the header and
        whole declarations), at most `below`."""
        states = ps.parse_conf.parse_table.states
        start = len(ps.state_stack) - 1 if below is None else min(below, len(ps.state_stack) - 1)
        for k in range(start, -1, -1):
            if shifts_on(states, ps.state_stack[:k + 1], "LET"):
                return k
        return None

    def report_unclosed(self, brace: Any, line: int, word: str) -> None:
        if not isinstance(brace, Token):
            return
        self.report(Diagnostic("E015", f"`{{` opened at line {brace.line}, column {brace.column} is never closed: "
                               f"`{word}` at line {line} starts a new declaration",
                               self.token_span(brace), f"add `}}` before line {line}"))


def _open_index(values: list[Any], kinds: tuple[str, ...]) -> int | None:
    """Index of the innermost opener of `kinds` on the value stack whose closer
    is not on the stack too (a closed block may wait there for its reduction)."""
    closed = 0
    for i in range(len(values) - 1, -1, -1):
        v = values[i]
        if not isinstance(v, Token):
            continue
        if v.type in _CLOSERS:
            closed += 1
        elif v.type in _OPENERS:
            if closed:
                closed -= 1
            elif v.type in kinds:
                return i
    return None


def shifts_on(states: Any, stack: list[Any], terminal: str) -> bool:
    """Would a parser with this state stack shift `terminal`, after reductions?"""
    stack = list(stack)
    while True:
        action = states[stack[-1]].get(terminal)
        if action is None:
            return False
        kind, arg = action
        if kind is Shift:
            return True
        size = len(arg.expansion)
        if size:
            del stack[-size:]
        stack.append(states[stack[-1]][arg.origin.name][1])


def _cannot_start_token(ch: str) -> bool:
    return not (ch.isspace() or ch.isalnum() or ch in "_\"'#;()[]{}=,.:/*+-~")


def _leading_word(text: str, start: int) -> str:
    """The identifier starting exactly at `start` (column 1), else ''."""
    end = start
    while end < len(text) and (text[end].isalnum() or text[end] == "_"):
        end += 1
    return text[start:end]


def _closer_text(opener: str) -> str:
    return {"LPAR": ")", "LSQB": "]", "LBRACE": "}"}[opener]


def _unquoted_name(text: str) -> str:
    body = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in text.strip('"'))
    return body if body and not body[0].isdigit() else "name"


def parse_recovering(parser: Lark, text: str, file: str,
                     failure: UnexpectedInput | None = None) -> tuple[Any, list[Diagnostic]]:
    """Parse `text` (or go on after the `failure` of a plain parse of it); the
    result (None if incomplete) and every syntax diagnostic, in order."""
    rec = Recovery(parser, text, file)
    try:
        result = rec.run(failure)
    except _TooManyErrors:
        result = None
    except SyntaxLimit as e:  # a guard stops the scan; keep what was found before it
        result = None
        rec.report(Diagnostic(e.code, e.message, Span.point(file, e.token.line or 1, e.token.column or 1,
                                                            len(str(e.token)) or 1), e.hint))
    # A line read again after an unclosed block may repeat a character error.
    diags = sorted(dict.fromkeys(rec.diagnostics), key=lambda d: (d.span.line, d.span.column) if d.span else (0, 0))
    return result, diags
