"""Property tests: generated valid specs survive formatting and JSON unchanged.

The generator writes random *valid* spec text covering every construct of the
grammar. Kinds come from the registry: for each kind a parameter recipe is
found once by trying candidate values against the real front end inside a
scaffold spec, so kinds added to the vocabulary are picked up, and kinds whose
required parameters no candidate satisfies are skipped. Each generated text is
then re-spaced token by token (random spaces and newlines) with comments in
random places, and checked:

- parse(fmt(text)) == parse(text); fmt(fmt(text)) == fmt(text); comments kept;
- parse(format_spec(s)) == s and spec_from_json(spec_to_json(s)) == s.
"""

from __future__ import annotations

import hashlib
import json
import random
import re
import tempfile
from collections import Counter
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

import compodsl
from compodsl import registry
from compodsl.errors import CompoError
from compodsl.formatter import format_spec, format_text
from compodsl.jsonio import spec_from_json, spec_to_json
from compodsl.parser import lark_parser, parse_source

HEADER = "compodsl 1\n"

# Names the scaffold declares, one of each thing a parameter may refer to.
CANDIDATES = [
    "1", "0.5", "2", "[0.4, 0.4]", "[1, 1, 1]", "[0, 0, 0]", '"x"', "true", "1..3", "3x3",
    "rgba(1, 0, 0, 1)", "obs.ee", "[obs.ee]", "sc_el", "[sc_el]", "sc_cam", "sc_robot", "sc_scene",
    "sc_obs", "[sc_obs]", "sc_cost", "sc_dov", "sc_dov.v1", "sc_skill", "[sc_skill]", "sc_tasks",
    "sc_univ", "sc_emb", "sc_att", "sc_rule", "[sc_rule]", "sc_let", "[1, 2]", "[0, 0]",
]


def _keywords() -> set[str]:
    words = set()
    for t in lark_parser().terminals:
        pattern = getattr(t.pattern, "value", "")
        if isinstance(pattern, str) and pattern.isidentifier():
            words.add(pattern)
    return words


@lru_cache(maxsize=1)
def reserved() -> frozenset[str]:
    return frozenset(_keywords() | set(registry.names()) | {"obs", "ref", "demo", "episode", "true", "false"})


def _parses(text: str) -> list[tuple[str, str]] | None:
    """None if the text checks clean, else (parameter, message) for each blamed parameter."""
    try:
        compodsl.parse(text, "probe.compo")
        return None
    except CompoError as e:
        out = [(m, d.message) for d in e.diagnostics for m in re.findall(r"(?:parameter|setting) `(\w+)`", d.message)]
        return out or [("?", "")]


# What a diagnostic says it expected -> the candidates worth trying first.
_TAGS = {"sc_el": "element", "[sc_el]": "element", "sc_cam": "camera", "sc_robot": "robot", "sc_scene": "scene",
         "sc_obs": "observation", "[sc_obs]": "observation", "sc_cost": "cost", "sc_dov": "dov", "sc_dov.v1": "dov",
         "sc_skill": "skill", "[sc_skill]": "skill", "sc_tasks": "tasks", "sc_univ": "universe", "sc_emb": "embedding",
         "sc_att": "attention", "sc_rule": "rule", "[sc_rule]": "rule", "sc_let": "let", '"x"': "string",
         "1..3": "range", "3x3": "size", "rgba(1, 0, 0, 1)": "colour", "obs.ee": "obs.", "[1, 1, 1]": "3 numbers",
         "[0, 0]": "2 numbers", "true": "true"}


def solve(fields: list[str], make: Callable[[dict[str, str]], str], scaffold: str,
          extra: list[tuple[str, str]] | None = None) -> dict[str, str] | None:
    """Candidate values for `fields` that make `scaffold + make(values)` check
    clean; after a failure, candidates matching what the message expected go first."""
    cands = [(c, _TAGS.get(c, "")) for c in CANDIDATES] + (extra or [])
    tried: dict[str, set[int]] = {f: {0} for f in fields}
    choice = dict.fromkeys(fields, 0)
    for _ in range(3 * len(cands)):
        values = {f: cands[i][0] for f, i in choice.items()}
        blamed = _parses(scaffold + make(values))
        if blamed is None:
            return values
        bad = {f: m for f, m in blamed if f in choice}
        if not bad:
            return None
        for f, message in bad.items():
            left = [i for i in range(len(cands)) if i not in tried[f]]
            if not left:
                return None
            hinted = [i for i in left if cands[i][1] and cands[i][1] in message.split("found")[0]]
            choice[f] = (hinted or left)[0]
            tried[f].add(choice[f])
    return None


def _call(name: str, values: dict[str, str]) -> str:
    return f"{name}(" + ", ".join(f"{k} = {v}" for k, v in values.items()) + ")"


def _required(kind: registry.Kind) -> list[str]:
    return [n for n, f in kind.schema.model_fields.items() if f.is_required()]


def _optional(kind: registry.Kind) -> list[str]:
    return [n for n, f in kind.schema.model_fields.items() if not f.is_required() and not n.startswith("_")]


_GUESS = {"camera": "sc_cam", "embedding": "sc_emb", "object": "sc_el", "objects": "[sc_el]", "world": "sc_el",
          "tasks": "sc_tasks", "dov": "sc_dov", "value": "sc_dov.v1", "init": "scratch()"}


def _role_calls() -> list[tuple[str, str]]:
    """A call of one kind per role, for parameters that take a role: one with
    no required parameters if there is one, else required ones guessed from
    their names (the probes that use them check them)."""
    out = []
    for role in registry.ROLES:
        if role in ("settings", "layer"):
            continue
        ks = sorted(registry.kinds(role), key=lambda k: len(_required(k)))
        for k in ks[:2]:
            call = _call(k.name, {p: _GUESS.get(p, "1") for p in _required(k)})
            out += [(call, role), (f"[{call}]", role)]
    return out


def _default_text(value: object) -> str | None:
    """A parameter's default written as DSL text, when it is plain data."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value) if value >= 0 else None
    if isinstance(value, str) and value.isprintable() and '"' not in value and "\\" not in value:
        return f'"{value}"'
    if isinstance(value, (list, tuple)) and value and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                           and x >= 0 for x in value):
        return "[" + ", ".join(repr(x) for x in value) + "]"
    return None


class Vocabulary:
    """Recipes (parameter text by field) for every kind the generator can use,
    and a scaffold declaring one thing of each sort for references."""

    def __init__(self) -> None:
        self.extra = _role_calls()
        self.scaffold = HEADER
        self.calls: dict[str, list[tuple[str, dict[str, str], dict[str, str]]]] = {}
        self.blocks: dict[str, tuple[dict[str, str], dict[str, str]]] = {}
        self.layers: list[tuple[str, tuple[str, ...], dict[str, str], dict[str, str]]] = []
        self._build()

    def _recipe(self, kind: registry.Kind, make: Callable[[dict[str, str]], str]) -> tuple[dict[str, str], dict[str, str]] | None:
        required = solve(_required(kind), make, self.scaffold, self.extra)
        if required is None:
            return None
        # Optional parameters from their defaults (valid by construction), kept if they check.
        optional: dict[str, str] = {}
        for f in _optional(kind):
            text = _default_text(kind.schema.model_fields[f].default)
            if text is not None:
                optional[f] = text
        if optional and _parses(self.scaffold + make({**required, **optional})) is not None:
            optional = {f: t for f, t in optional.items() if _parses(self.scaffold + make({**required, f: t})) is None}
        return required, optional

    def _declare(self, line: str) -> bool:
        if _parses(self.scaffold + line + "\n") is None:
            self.scaffold += line + "\n"
            return True
        return False

    def _first(self, role: str, decl: Callable[[str], str]) -> None:
        for k in registry.kinds(role):
            r = solve(_required(k), lambda v, k=k: decl(_call(k.name, v)), self.scaffold, self.extra)
            if r is not None and self._declare(decl(_call(k.name, r))):
                return

    def _build(self) -> None:
        self._declare("let sc_let = 1")
        self._first("element", lambda c: f"element sc_el = {c}")
        self._first("camera", lambda c: f"camera sc_cam = {c}")
        self._first("robot", lambda c: f"robot sc_robot = {c}")
        self._declare("scene sc_scene { sc_el }")
        self._first("observation", lambda c: f"observation sc_obs {{ extrinsic f = {c} }}")
        self._first("cost", lambda c: f"cost sc_cost {{ extrinsic f = {c} }}")
        self._first("predicate", lambda c: f"skill sc_skill {{ success {c} }}")
        self._declare("tasks sc_tasks = [sc_skill]")
        self._first("task", lambda c: f"dov sc_dov {{ v1 = {c} }}")
        self._block_decl("universe", "universe sc_univ = sc_dov")
        self._declare("embedding sc_emb(x) { dense 4 }")
        self._block_decl("attention", "attention sc_att[sc_dov]")
        self._block_decl("rule", "rule sc_rule")
        for k in registry.kinds():
            if k.role in ("settings",):
                block = k.name.split(":")[0]
                r = self._recipe(k, lambda v, block=block: self._block_text(block, v))
                if r is not None:
                    self.blocks[block] = r
            elif k.role == "layer":
                r = self._recipe(k, lambda v, k=k: f"arch probe_a(x) {{ {k.name} {self._kw(v)} }}\n")
                if r is not None:
                    self.layers.append((k.name, k.positional, *r))
            else:
                wrap = self._wrapper(k.role)
                if wrap is not None:
                    r = self._recipe(k, lambda v, k=k, wrap=wrap: wrap(_call(k.name, v)) + "\n")
                    if r is not None:
                        self.calls.setdefault(k.role, []).append((k.name, *r))

    def _block_decl(self, block: str, head: str) -> None:
        kind = registry.get(f"{block}:settings")
        if kind is None:
            self._declare(head + " { }")
            return
        r = solve(_required(kind), lambda v: head + " { " + self._kw(v) + " }\n", self.scaffold, self.extra)
        if r is not None:
            self._declare(head + " { " + self._kw(r) + " }")

    @staticmethod
    def _kw(values: dict[str, str]) -> str:
        return " ".join(f"{k} = {v}" for k, v in values.items())

    def _block_text(self, block: str, v: dict[str, str]) -> str:
        heads = {
            "scene": "scene probe_s", "universe": "universe probe_u = sc_dov", "attention": "attention probe_at",
            "skill": "skill probe_k", "rule": "rule probe_r", "train": "train", "evaluate": "evaluate",
            "tasks": "tasks probe_t = [sc_skill]",
        }
        head = heads.get(block, block)
        body = self._kw(v)
        if block == "skill":
            body = f"success {self.scaffold_predicate()} " + body
        return f"{head} {{ {body} }}\n"

    def scaffold_predicate(self) -> str:
        m = re.search(r"skill sc_skill \{ success (.*) \}", self.scaffold)
        return m.group(1) if m else "true"

    def _wrapper(self, role: str) -> Callable[[str], str] | None:
        return {
            "robot": lambda c: f"robot probe = {c}",
            "element": lambda c: f"element probe = {c}",
            "camera": lambda c: f"camera probe = {c}",
            "task": lambda c: f"dov probe_d {{ v = {c} }}",
            "observation": lambda c: f"observation probe_o {{ intrinsic f = {c} }}",
            "cost": lambda c: f"cost probe_c {{ extrinsic f = {c} }}",
            "predicate": lambda c: f"skill probe_k {{ success {c} }}",
            "loss": lambda c: f"constraint probe_k: sc_emb(obs.a) ~ sc_emb(obs.b) loss {c}",
            "case": lambda c: f"evaluate {{ case probe = {c} }}",
            "value": lambda c: f"let probe = {c}",
            "expert": lambda c: f"train {{ expert = {c} }}",
            "method": lambda c: f"train {{ method = {c} }}",
            "optimizer": lambda c: f"train {{ optimizer = {c} }}",
            "metric": lambda c: f"evaluate {{ metric = {c} }}",
            "baseline": lambda c: f"evaluate {{ baselines = [{c}] }}",
        }.get(role)


@lru_cache(maxsize=1)
def vocabulary() -> Vocabulary:
    """Built once per registry and test version (the search takes seconds), then
    reused from the temp folder; any change to a kind's schema rebuilds it."""
    fingerprint = hashlib.sha256(Path(__file__).read_bytes())
    for k in sorted(registry.kinds(), key=lambda k: k.name):
        fingerprint.update(repr((k.name, k.role, k.positional, k.schema.model_fields)).encode())
    cache = Path(tempfile.gettempdir()) / f"compodsl-vocabulary-{fingerprint.hexdigest()[:16]}.json"
    v = Vocabulary.__new__(Vocabulary)
    try:
        v.__dict__.update(json.loads(cache.read_text()))
        v.layers = [(n, tuple(p), r, o) for n, p, r, o in v.layers]
        v.calls = {role: [tuple(x) for x in xs] for role, xs in v.calls.items()}  # type: ignore[misc]
        v.blocks = {b: (r, o) for b, (r, o) in v.blocks.items()}
        v.extra = [(c, t) for c, t in v.extra]
        return v
    except (OSError, ValueError, TypeError, KeyError):
        pass
    v = Vocabulary()
    try:
        cache.write_text(json.dumps(v.__dict__))
    except OSError:
        pass
    return v


# ---- strategies ------------------------------------------------------------------
names = st.from_regex(r"[a-z][a-z0-9_]{0,6}", fullmatch=True).filter(lambda n: n not in reserved())
numbers = st.one_of(
    st.integers(0, 10**6).map(str),
    st.floats(0, 1e6, allow_nan=False, allow_infinity=False).map(repr).filter(lambda t: "e" not in t or "." in t),
    st.sampled_from(["1e-3", "2.5e+4", "0.000", "007", "1E5"]),
)
strings = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=8).map(
    lambda s: '"' + "".join({'"': '\\"', "\\": "\\\\", "\n": "\\n"}.get(c, c) if c.isprintable() or c == "\n"
                            else f"\\u{ord(c):04x}" for c in s) + '"')


def values(depth: int = 2) -> st.SearchStrategy[str]:
    leaf = st.one_of(
        numbers, numbers.map(lambda n: "-" + n), strings, st.sampled_from(["true", "false", "3x3", "10x2"]),
        st.tuples(st.integers(0, 5), st.integers(5, 9)).map(lambda r: f"{r[0]}..{r[1]}"),
    )
    if depth == 0:
        return leaf
    sub = values(depth - 1)
    return st.one_of(
        leaf,
        st.lists(sub, max_size=4).map(lambda xs: "[" + ", ".join(xs) + "]"),
        st.tuples(numbers, st.sampled_from("+-*/"), numbers, st.sampled_from("+-*/"), numbers).map(
            lambda t: f"{t[0]} {t[1]} ({t[2]} {t[3]} -{t[4]})"),
    )


def kind_call(draw: st.DrawFn, role: str) -> str | None:
    recipes = vocabulary().calls.get(role)
    if not recipes:
        return None
    name, required, optional = draw(st.sampled_from(recipes))
    opt = draw(st.lists(st.sampled_from(sorted(optional)), unique=True)) if optional else []
    return _call(name, {**required, **{k: optional[k] for k in opt}})


def layer(draw: st.DrawFn) -> str:
    name, positional, required, optional = draw(st.sampled_from(vocabulary().layers))
    params = {**required, **{k: optional[k] for k in draw(st.lists(st.sampled_from(sorted(optional)), unique=True))}} \
        if optional else dict(required)
    simple = re.compile(r"\d+(\.\d+)?|\d+x\d+|\"[^\"]*\"|[a-z_]+\.[a-z_.]+")
    args, kwargs = [], []
    for p in positional:  # positional while the values are plain atoms, in order
        if p in params and simple.fullmatch(params[p]) and len(args) == positional.index(p):
            args.append(params.pop(p))
    kwargs = [f"{k} = {v}" for k, v in params.items()]
    return " ".join([name, *args, *kwargs])


def pipeline(draw: st.DrawFn) -> str:
    return " -> ".join(layer(draw) for _ in range(draw(st.integers(1, 7))))


def settings_text(draw: st.DrawFn, block: str) -> str:
    recipe = vocabulary().blocks.get(block)
    if recipe is None:
        return ""
    required, optional = recipe
    chosen = {**required, **{k: optional[k] for k in draw(st.lists(st.sampled_from(sorted(optional)), unique=True))}} \
        if optional else dict(required)
    return " ".join(f"{k} = {v}" for k, v in chosen.items())


@st.composite
def spec_texts(draw: st.DrawFn) -> str:
    """A valid spec using (with luck) every construct, as canonical-ish text."""
    v = vocabulary()
    ns = iter(draw(st.lists(names, min_size=90, max_size=90, unique=True)))
    out = [v.scaffold.rstrip("\n")]
    lib = next(ns)
    out.append(f'import "lib/{lib}.compo"' + draw(st.sampled_from(["", f" as {next(ns)}"])))
    for _ in range(draw(st.integers(0, 3))):
        out.append(f"let {next(ns)} = {draw(values())}")
    for role in ("robot", "element", "camera"):
        for _ in range(draw(st.integers(0, 2))):
            c = kind_call(draw, role)
            if c:
                out.append(f"{role} {next(ns)} = {c}")
    if "scene" in v.blocks:
        out.append(f"scene {next(ns)} {{ sc_el {settings_text(draw, 'scene')} }}")
    for word, role in (("observation", "observation"), ("cost", "cost")):
        fields = [f"{draw(st.sampled_from(['intrinsic', 'extrinsic']))} {next(ns)} = "
                  f"{draw(st.sampled_from(['', '0.5 * ']))}{c}"
                  for c in (kind_call(draw, role) for _ in range(draw(st.integers(0, 3)))) if c]
        out.append(f"{word} {next(ns)} {{ {' '.join(fields)} }}")
    dovs = []
    for _ in range(draw(st.integers(1, 2))):
        name, vals = next(ns), []
        for _ in range(draw(st.integers(1, 3))):
            task = kind_call(draw, "task")
            vals.append((next(ns), task if task and draw(st.booleans()) else draw(values(0))))
        members = " ".join(f"{n} = {t}" for n, t in vals)
        if draw(st.booleans()):
            members += " sc_robot"
        out.append(f"dov {name} {{ {members} }}")
        dovs.append((name, [n for n, _ in vals]))
    if "universe" in v.blocks:
        patterns = [
            "/".join(draw(st.sampled_from([*vals, "*"])) for _, vals in dovs) for _ in range(draw(st.integers(0, 3)))
        ]
        holdout = f" holdout {', '.join(patterns[:2])}" if patterns[:2] else ""
        train = f" train {patterns[2]}" if patterns[2:] else ""
        out.append(f"universe {next(ns)} = {' * '.join(d for d, _ in dovs)} {{ {settings_text(draw, 'universe')}"
                   f"{holdout}{train} }}")
    arch = next(ns)
    out.append(f"arch {arch}({', '.join(draw(st.lists(names, max_size=3, unique=True)))}) {{ {pipeline(draw)} }}")
    out_name = next(ns)
    for i, (d, _) in enumerate(dovs):
        body = f"= {arch}" if draw(st.booleans()) else f"{{ {pipeline(draw)} }}"
        inputs = ", ".join(draw(st.lists(st.sampled_from(["obs.ee", "obs.intrinsic", "ref.first.image",
                                                              "sc_emb(obs.image) - sc_emb(ref.last)"]), max_size=3)))
        output = "action" if i == len(dovs) - 1 else out_name
        out.append(f"module {next(ns)}[{d}]({inputs}) -> {output} {body}")
    emb = next(ns)
    out.append(f"embedding {emb}({next(ns)}) " + (f"= {arch}" if draw(st.booleans()) else f"{{ {pipeline(draw)} }}"))
    if "attention" in v.blocks:
        out.append(f"attention {next(ns)}[{dovs[0][0]}] {{ {settings_text(draw, 'attention')} }}")
    loss = kind_call(draw, "loss")
    if loss:
        out.append(f"constraint {next(ns)}: {emb}(demo.first) - {emb}(demo.last) ~ {emb}(demo.t) * 2 loss {loss}")
    skills = []
    for _ in range(draw(st.integers(1, 3))):
        preds = [p for p in (kind_call(draw, "predicate") for _ in range(draw(st.integers(1, 2)))) if p]
        if not preds:
            break
        change = [draw(st.sampled_from(["", " increases", " decreases", " unchanged"])) for _ in preds]
        succ = " and ".join(p + c for p, c in zip(preds, change, strict=True))
        params = draw(st.sampled_from(["", "()", f"({next(ns)})"]))
        name = next(ns)
        skills.append(name)
        out.append(f"skill {name}{params} {{ success {succ} {settings_text(draw, 'skill')} }}")
    if "rule" in v.blocks:
        out.append(f"rule {next(ns)} {{ {settings_text(draw, 'rule')} }}")
    pool = ", ".join(skills or ["sc_skill"])
    sample = draw(st.sampled_from([f"[{pool}]", f"sample [{pool}] length 1..3",
                                   f"sample [{pool}] length 2..4 with replacement",
                                   f"sample [{pool}] length 1..1 without replacement"]))
    tasks_settings = settings_text(draw, "tasks")
    out.append(f"tasks {next(ns)} = {sample}" + (f" {{ {tasks_settings} }}" if tasks_settings or draw(st.booleans())
                                                else ""))
    for block in ("train", "evaluate"):
        items = [settings_text(draw, block)]
        if block in v.blocks:
            optional = v.blocks[block][1]
            for _ in range(draw(st.integers(0, 2))):
                keys = draw(st.lists(st.sampled_from(sorted(optional)), min_size=1, unique=True)) if optional else []
                items.append(f"budget {next(ns)} {{ {' '.join(f'{k} = {optional[k]}' for k in keys)} }}")
        case = kind_call(draw, "case")
        if case and block == "evaluate":
            items.append(f"case {next(ns)} = {case}")
        name = draw(st.sampled_from(["", " " + next(ns)]))
        out.append(f"{block}{name} {{ {' '.join(items)} }}")
    return "\n".join(out) + "\n"


TOKEN = re.compile(r'"(?:[^"\\\n]|\\.)*"|->|\.\.|[0-9]+x[0-9]+|[0-9]+(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?'
                   r"|[A-Za-z_][A-Za-z0-9_]*|#[^\n]*|\S")


@st.composite
def messy(draw: st.DrawFn, text: str) -> tuple[str, list[str]]:
    """The same tokens with random spacing and comments between them (one
    drawn seed drives a PRNG, so long files stay cheap for hypothesis)."""
    rng = random.Random(draw(st.integers(0, 2**32)))
    out: list[str] = []
    comments: list[str] = []
    for i, tok in enumerate(TOKEN.findall(text)):
        out.append(tok)
        if tok.startswith("#"):
            comments.append(tok)
            out.append("\n")
        elif i > 1 and rng.random() < 0.06:
            c = f"# c{len(comments)}" + rng.choice(["", " note", "  tail ", " # x", ' "q"'])
            comments.append(c.rstrip())
            out.append(rng.choice(["  ", " "]) + c + "\n" + rng.choice(["", "  ", "\n"]))
        else:
            out.append(rng.choice([" "] * 6 + ["\n", "  ", "\n\n  ", "\t"]))
    return "".join(out), comments


PROFILE = settings(max_examples=60, derandomize=True, deadline=None, phases=[Phase.explicit, Phase.generate],
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                          HealthCheck.filter_too_much])


def test_vocabulary_covers_the_registry() -> None:
    """The recipe search finds parameters for most kinds (robust to new ones)."""
    v = vocabulary()
    found = sum(len(r) for r in v.calls.values()) + len(v.layers) + len(v.blocks)
    usable = [k for k in registry.kinds() if k.role in ("layer", "settings") or v._wrapper(k.role) is not None]
    assert found >= 0.6 * len(usable), (found, len(usable))
    for role in ("robot", "element", "camera", "task", "observation", "predicate", "loss"):
        assert v.calls.get(role), role
    for block in ("universe", "train", "evaluate"):
        assert block in v.blocks, block


def same(a: compodsl.ir.Spec, b: compodsl.ir.Spec) -> None:
    """Equal specs, failing on the first differing declaration."""
    for x, y in zip(a.decls, b.decls, strict=True):
        assert x == y, (x, y)
    assert a == b


@PROFILE
@given(st.data())
def test_generated_specs_round_trip(data: st.DataObject) -> None:
    text = data.draw(spec_texts())
    spec = compodsl.parse(text, "gen.compo")
    again = compodsl.parse(format_spec(spec), "gen.compo")
    assert again == spec
    assert spec_from_json(spec_to_json(spec), "gen.json") == spec

    noisy, comments = data.draw(messy(text))
    assert compodsl.parse(noisy, "gen.compo") == spec
    once = format_text(noisy, "gen.compo")
    same(compodsl.parse(once, "gen.compo"), spec)
    assert format_text(once, "gen.compo") == once
    kept = [c.text for c in parse_source(once, "gen.compo").comments]
    assert Counter(kept) == Counter(comments)
    assert all(len(line) <= 100 or "#" in line or '"' in line for line in once.splitlines())


# ---- IR built in Python ------------------------------------------------------------
def ir_values(depth: int = 3) -> st.SearchStrategy[compodsl.ir.Node]:
    """Plain-data IR values as `parse` builds them (a negative literal is a
    negative `Number`; `Neg` negates anything else)."""
    ir = compodsl.ir
    unsigned = st.one_of(st.integers(0, 10**30), st.floats(0, allow_nan=False, allow_infinity=False))
    signed = st.one_of(st.integers(-10**30, 10**30), st.floats(allow_nan=False, allow_infinity=False))
    leaf = st.one_of(
        signed.map(lambda v: ir.Number(value=v)),
        st.text(st.characters(exclude_categories=[]), max_size=12).map(lambda s: ir.String(value=s)),
        st.booleans().map(lambda b: ir.Bool(value=b)),
        st.tuples(st.integers(0, 99), st.integers(0, 99)).map(lambda t: ir.Size(rows=t[0], cols=t[1])),
        st.tuples(unsigned, unsigned).map(lambda t: ir.Range(lo=t[0], hi=t[1])),
    )
    if depth == 0:
        return leaf
    sub = ir_values(depth - 1)
    return st.one_of(
        leaf,
        st.lists(sub, max_size=4).map(lambda xs: ir.List(items=tuple(xs))),
        sub.filter(lambda x: not isinstance(x, ir.Number)).map(lambda x: ir.Neg(operand=x)),
        st.tuples(st.sampled_from("+-*/"), sub, sub).map(lambda t: ir.BinOp(op=t[0], left=t[1], right=t[2])),
    )


@settings(max_examples=150, derandomize=True, deadline=None)
@given(st.lists(ir_values(), min_size=1, max_size=6))
def test_python_built_values_print_and_read_back_equal(values: list[compodsl.ir.Node]) -> None:
    ir = compodsl.ir
    spec = ir.Spec(decls=tuple(ir.Let(name=f"v{i}", value=v) for i, v in enumerate(values)))
    text = compodsl.format(spec)
    assert compodsl.parse(text) == spec
    assert format_text(text) == text
    assert spec_from_json(spec_to_json(spec)) == spec


SHIPPED = sorted((Path(__file__).resolve().parents[2] / "specs").rglob("*.compo"))


@settings(max_examples=40, derandomize=True, deadline=None, phases=[Phase.explicit, Phase.generate],
          suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_shipped_specs_respaced_with_comments_format_the_same(data: st.DataObject) -> None:
    """The thesis specs, every token re-spaced and comments dropped in anywhere."""
    path = data.draw(st.sampled_from(SHIPPED))
    text = path.read_text(encoding="utf-8")
    noisy, comments = data.draw(messy(text))
    once = format_text(noisy, str(path))
    same(compodsl.parse(once, str(path)), compodsl.parse(text, str(path)))
    assert format_text(once, str(path)) == once
    assert Counter(c.text for c in parse_source(once).comments) == Counter(comments)
