"""Stage 2, resolve: surface AST -> IR, binding every name.

Per file: declarations are collected (duplicates reported), then every name
is bound — to a local declaration, an import alias (`arms.arm3`), a parameter,
a module output, a builtin root (`obs`, `ref`, `demo`) or a registered kind —
and every call of a registered kind is checked against its parameter schema.
`load_file` follows imports (relative to the importing file, then the library
path), loads each file once, reports cycles with their chain and refuses paths
that leave the allowed roots.
"""

from __future__ import annotations

import difflib
import os
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from pydantic import ValidationError

from compodsl import ast, ir, registry
from compodsl.errors import (
    CompoError,
    Diagnostic,
    DiagnosticSink,
    ResolveError,
    SourceMap,
    did_you_mean,
)
from compodsl.parser import parse_source
from compodsl.spans import Span
from compodsl.vocabulary.types import CallValue, DeclRef, PathRef, describe, with_article

BUILTIN_ROOTS = {
    "obs": "the current observation of the world",
    "ref": "the reference trajectory (task sequences, §6.3)",
    "demo": "the trajectory being imitated",
    "episode": "the current episode",
}
MAX_IMPORT_DEPTH = 32
MAX_LET_CHAIN = 64
PROJECT_FILE = "compodsl.toml"

_DECL_KINDS: dict[type, str] = {
    ast.Let: "let", ast.Element: "element", ast.Scene: "scene", ast.Observation: "observation",
    ast.Cost: "cost", ast.Dov: "dov", ast.Universe: "universe", ast.Arch: "arch",
    ast.Module: "module", ast.Embedding: "embedding", ast.Attention: "attention",
    ast.Constraint: "constraint", ast.Skill: "skill", ast.Rule: "rule", ast.Tasks: "tasks",
}


class _Deferred(Exception):
    """A value depends on an import that is not loaded (plain `parse`)."""


@dataclass
class _Symbol:
    kind: str  # ir kind: "let", "element", ..., "output", "param", "alias"
    span: Span
    role: str | None = None  # element role
    node: Any = None


@dataclass
class FileResolver:
    """Resolves one file's AST against its already-loaded imports."""

    src: ast.SourceFile
    library: dict[str, ir.Spec] | None  # None: imports not loaded (plain parse)
    sink: DiagnosticSink = field(default_factory=DiagnosticSink)
    symbols: dict[str, _Symbol] = field(default_factory=dict)
    aliases: dict[str, Span] = field(default_factory=dict)
    outputs: dict[str, _Symbol] = field(default_factory=dict)
    modules: dict[str, Span] = field(default_factory=dict)
    params: frozenset[str] = frozenset()
    expanding: list[str] = field(default_factory=list)  # lets being followed by `to_py`

    # ---- declarations -------------------------------------------------------
    def collect(self) -> None:
        for d in self.src.decls:
            if isinstance(d, ast.Import):
                alias = d.alias or import_alias(d.path)
                if not alias.isidentifier():
                    self.sink.error("E108", f"cannot derive a namespace from \"{d.path}\"", d.span,
                                    "name it: `import \"...\" as name`")
                elif alias in self.aliases or alias in self.symbols:
                    self.sink.error("E102", f"`{alias}` is already defined", d.span,
                                    "give the import another name with `as`")
                else:
                    self.aliases[alias] = d.span
                continue
            kind = _DECL_KINDS.get(type(d))
            if kind is None:
                continue
            name = d.name  # type: ignore[union-attr]
            if isinstance(d, ast.Module):
                self._collect_module(d)
                continue
            assert isinstance(name, str)
            if name in self.symbols or name in self.aliases:
                prev = self.symbols[name].span if name in self.symbols else self.aliases[name]
                self.sink.error("E102", f"`{name}` is already defined at line {prev.line}", d.span,
                                "rename one of the two declarations")
                continue
            self.symbols[name] = _Symbol(kind, d.span, getattr(d, "role", None), d)

    def _collect_module(self, d: ast.Module) -> None:
        """Module families live in their own namespace (the thesis names them
        after their DoV: `module task[task]`); their outputs are in scope."""
        if d.name in self.modules:
            self.sink.error("E102", f"module `{d.name}` is already defined at line {self.modules[d.name].line}",
                            d.span, "rename one of the two module families")
        self.modules.setdefault(d.name, d.span)
        if d.output in self.outputs and d.output != "action":
            self.sink.error("E102", f"output `{d.output}` is already produced by module "
                            f"`{self.outputs[d.output].node.name}`", d.span,
                            "give each module family its own output name")
        elif d.output in self.symbols:
            self.sink.error("E102", f"output `{d.output}` has the name of declaration at line "
                            f"{self.symbols[d.output].span.line}", d.span, "rename the output")
        self.outputs.setdefault(d.output, _Symbol("output", d.span, None, d))

    def run(self) -> ir.Spec:
        self.collect()
        decls: list[Any] = []
        for d in self.src.decls:
            try:
                out = self.decl(d)
            except CompoError as e:  # a nested check that gave up on this declaration
                self.sink.extend(e.diagnostics)
                continue
            if out is not None:
                decls.append(out)
        self._check_block_names(decls)
        return ir.Spec.make(version=self.src.version, file=self.src.span.file, decls=tuple(decls),
                            library=dict(self.library or {}), span=self.src.span, kind="spec")

    def _check_block_names(self, decls: list[Any]) -> None:
        """A train block's `after` and an evaluate block's `runs` name train blocks of this
        file: a name that is none would otherwise pass `check` and be skipped, or fail, at run time."""
        names = [d.name for d in decls if isinstance(d, ir.Train) and d.name]
        for d in decls:
            if not isinstance(d, (ir.Train, ir.Evaluate)):
                continue
            key = "after" if isinstance(d, ir.Train) else "runs"
            for item in ir.listed_strings(d, key):
                if item.value not in names:
                    hint = did_you_mean(item.value, names) or (
                        "train blocks here: " + ", ".join(f"`{n}`" for n in names) if names
                        else "name a train block (`train NAME { ... }`) to refer to it")
                    self.sink.error("E115", f"`{key}` names `{item.value}`, which is no train block of this file",
                                    item.span, hint)

    def decl(self, d: ast.Decl) -> Any:
        method = getattr(self, "d_" + type(d).__name__.lower())
        return method(d)

    def d_import(self, d: ast.Import) -> ir.Import:
        return ir.Import.make(kind="import", path=d.path, alias=d.alias or import_alias(d.path), span=d.span)

    def d_let(self, d: ast.Let) -> ir.Let:
        self._check_let_chain(d)
        value = self.expr(d.value)
        return ir.Let.make(kind="let", name=d.name, value=value, span=d.span)

    def _check_let_chain(self, d: ast.Let) -> None:
        """`let a = b` where `b` is a let: follow the chain (iteratively) for
        cycles and absurd depth, which would otherwise recurse without end."""
        chain = [d.name]
        value = d.value
        while isinstance(value, ast.Name) and len(value.parts) == 1:
            sym = self.symbols.get(value.parts[0])
            if sym is None or sym.kind != "let":
                return
            if sym.node.name == d.name:
                self.sink.error("E114", f"`let {d.name}` refers to itself: " + " -> ".join([*chain, d.name]),
                                d.span, "give one of them a value that is not another let's name")
                return
            if sym.node.name in chain or len(chain) > MAX_LET_CHAIN:
                if len(chain) > MAX_LET_CHAIN and not any(i.code == "E054" for i in self.sink.items):
                    self.sink.error("E054", f"`let {d.name}` names a let that names a let ... more than "
                                    f"{MAX_LET_CHAIN} deep", d.span, "give the value directly")
                return
            chain.append(sym.node.name)
            value = sym.node.value

    def d_element(self, d: ast.Element) -> ir.Element:
        call = self.expr(d.value)
        assert isinstance(call, ir.Call)
        self.check_call(call, d.value, roles=(d.role,), context=f"a `{d.role}` declaration")
        return ir.Element.make(kind="element", role=d.role, name=d.name, value=call, span=d.span)

    def d_scene(self, d: ast.Scene) -> ir.Scene:
        members = []
        for item in d.items:
            if isinstance(item, ast.Member):
                ref = self.name(item.name)
                self.expect_decl(ref, item.name, ("element",), "a scene member")
                members.append(ref)
        settings = self.settings([i for i in d.items if isinstance(i, ast.Setting)], "scene", d)
        return ir.Scene.make(kind="scene", name=d.name, members=tuple(members), settings=settings, span=d.span)

    def _fields(self, fields: Sequence[ast.SplitField], roles: tuple[str, ...], what: str) -> tuple[ir.SplitField, ...]:
        out, seen = [], set()
        for f in fields:
            if f.name in seen:
                self.sink.error("E102", f"{what} field `{f.name}` is defined twice", f.span, "remove or rename one")
            seen.add(f.name)
            value = self.expr(f.value)
            self.check_tree(value, f.value, roles)
            out.append(ir.SplitField.make(kind="field", side=f.side, name=f.name, value=value, span=f.span))
        return tuple(out)

    def d_observation(self, d: ast.Observation) -> ir.Observation:
        return ir.Observation.make(kind="observation", name=d.name,
                                   fields=self._fields(d.fields, ("observation",), "observation"), span=d.span)

    def d_cost(self, d: ast.Cost) -> ir.Cost:
        return ir.Cost.make(kind="cost", name=d.name, terms=self._fields(d.terms, ("cost",), "cost"), span=d.span)

    def d_dov(self, d: ast.Dov) -> ir.Dov:
        values: list[ir.DovValue] = []
        seen: dict[str, ast.Node] = {}
        value: Any
        node: ast.Node
        for item in d.items:
            if isinstance(item, ast.Member):
                name, value, node = item.name.parts[-1], self.name(item.name), item.name
            elif isinstance(item, ast.Setting):
                name, value, node = item.name, self.expr(item.value), item.value
            else:
                continue
            if name in seen:
                self.sink.error("E102", f"value `{name}` of dov `{d.name}` is defined twice", item.span,
                                "each value of a degree of variation needs its own name")
            seen[name] = item
            if isinstance(value, ir.Call):
                self.check_call(value, cast(ast.Call, node), roles=("task", "robot", "element"),
                                context=f"a value of dov `{d.name}`")
            elif isinstance(value, ir.Ref):
                self.expect_decl(value, node, ("element", "let", "skill"), f"a value of dov `{d.name}`")
            values.append(ir.DovValue.make(kind="dov_value", name=name, value=value, span=item.span))
        if not values:
            self.sink.error("E109", f"dov `{d.name}` has no values", d.span, "list at least one value")
        return ir.Dov.make(kind="dov", name=d.name, values=tuple(values), span=d.span)

    def d_universe(self, d: ast.Universe) -> ir.Universe:
        dovs = []
        for n in d.dovs:
            ref = self.name(n)
            self.expect_decl(ref, n, ("dov",), "a universe factor")
            dovs.append(ref)
        holdout = [_pattern(p) for i in d.items if isinstance(i, ast.Holdout) for p in i.patterns]
        train = [_pattern(p) for i in d.items if isinstance(i, ast.TrainWorlds) for p in i.patterns]
        for p in holdout + train:
            if len(p.parts) != len(dovs):
                self.sink.error("E110", f"world `{p.text}` names {len(p.parts)} value(s) but universe "
                                f"`{d.name}` has {len(dovs)} dov(s)", p.span,
                                "write one value per dov, in order: " + "/".join(r.text for r in dovs))
        settings = self.settings([i for i in d.items if isinstance(i, ast.Setting)], "universe", d)
        return ir.Universe.make(kind="universe", name=d.name, dovs=tuple(dovs), settings=settings,
                                holdout=tuple(holdout), train=tuple(train), span=d.span)

    def d_arch(self, d: ast.Arch) -> ir.Arch:
        with self.scope(d.params):
            pipeline = self.pipeline(d.pipeline)
        return ir.Arch.make(kind="arch", name=d.name, params=d.params, pipeline=pipeline, span=d.span)

    def _body(self, body: ast.Pipeline | ast.ArchUse) -> tuple[ir.Pipeline | None, ir.Ref | None]:
        if isinstance(body, ast.ArchUse):
            ref = self.name(body.arch)
            self.expect_decl(ref, body.arch, ("arch",), "an architecture")
            return None, ref
        return self.pipeline(body), None

    def d_module(self, d: ast.Module) -> ir.Module:
        dov = None
        if d.dov is not None:
            dov = self.name(d.dov)
            self.expect_decl(dov, d.dov, ("dov",), "the index of a module family")
        inputs = tuple(self.expr(x) for x in d.inputs)
        pipeline, arch = self._body(d.body)
        return ir.Module.make(kind="module", name=d.name, dov=dov, inputs=inputs, output=d.output,
                              pipeline=pipeline, arch=arch, span=d.span)

    def d_embedding(self, d: ast.Embedding) -> ir.Embedding:
        with self.scope(d.params):
            pipeline, arch = self._body(d.body)
        return ir.Embedding.make(kind="embedding", name=d.name, params=d.params, pipeline=pipeline,
                                 arch=arch, span=d.span)

    def d_attention(self, d: ast.Attention) -> ir.Attention:
        dov = None
        if d.dov is not None:
            dov = self.name(d.dov)
            self.expect_decl(dov, d.dov, ("dov",), "the index of an attention slot")
        settings = self.settings(d.settings, "attention", d)
        return ir.Attention.make(kind="attention", name=d.name, dov=dov, settings=settings, span=d.span)

    def d_constraint(self, d: ast.Constraint) -> ir.Constraint:
        lhs, rhs, loss = self.expr(d.lhs), self.expr(d.rhs), self.expr(d.loss)
        self.check_tree(loss, d.loss, ("loss",), top_roles=("loss",))
        return ir.Constraint.make(kind="constraint", name=d.name, lhs=lhs, rhs=rhs, loss=loss, span=d.span)

    def d_skill(self, d: ast.Skill) -> ir.Skill:
        with self.scope(d.params or ()):
            preds = []
            for item in d.items:
                if isinstance(item, ast.Success):
                    for p in item.predicates:
                        e = self.expr(p.expr)
                        self.check_tree(e, p.expr, ("predicate",), top_roles=("predicate",))
                        preds.append(ir.Predicate.make(kind="predicate", expr=e, change=p.change, span=p.span))
            settings = self.settings([i for i in d.items if isinstance(i, ast.Setting)], "skill", d)
        if not preds:
            self.sink.error("E111", f"skill `{d.name}` has no `success` predicate", d.span,
                            "say when it is done, e.g. `success count(tree) decreases`")
        return ir.Skill.make(kind="skill", name=d.name, params=d.params, success=tuple(preds),
                             settings=settings, span=d.span)

    def d_rule(self, d: ast.Rule) -> ir.Rule:
        return ir.Rule.make(kind="rule", name=d.name, settings=self.settings(d.settings, "rule", d), span=d.span)

    def d_tasks(self, d: ast.Tasks) -> ir.Tasks:
        fam = d.family
        lst = fam.items if isinstance(fam, ast.Sample) else fam
        items = tuple(self.expr(x) for x in lst.items)
        for v, node in zip(items, lst.items):
            if isinstance(v, ir.Ref):
                self.expect_decl(v, node, ("skill", "tasks"), "a task family member")
        settings = self.settings(d.settings, "tasks", d)
        if isinstance(fam, ast.Sample):
            lo, hi = fam.length.lo.value, fam.length.hi.value
            if lo > hi or lo < 1:
                self.sink.error("E112", f"task length range {lo}..{hi} is empty", fam.length.span,
                                "write `length lo..hi` with 1 <= lo <= hi")
            return ir.Tasks.make(kind="tasks", name=d.name, items=items, sample=True,
                                 length=ir.Range.make(kind="range", lo=lo, hi=hi, span=fam.length.span),
                                 replacement=fam.replacement, settings=settings, span=d.span)
        return ir.Tasks.make(kind="tasks", name=d.name, items=items, sample=False, length=None,
                             replacement=None, settings=settings, span=d.span)

    def d_run(self, d: ast.Run) -> ir.Train | ir.Evaluate:
        settings = self.settings([i for i in d.items if isinstance(i, ast.Setting)], d.block, d)
        budgets, cases = [], []
        for item in d.items:
            if isinstance(item, ast.Budget):
                budgets.append(ir.Budget.make(kind="budget", name=item.name,
                                              settings=self.settings(item.settings, d.block, item, partial=True,
                                                                     inherited=settings),
                                              span=item.span))
            elif isinstance(item, ast.Case):
                v = self.expr(item.value)
                self.check_tree(v, item.value, ("case",), top_roles=("case",))
                cases.append(ir.Case.make(kind="case", name=item.name, value=v, span=item.span))
        cls = ir.Train if d.block == "train" else ir.Evaluate
        return cls.make(kind=d.block, name=d.name, settings=settings, budgets=tuple(budgets),
                        cases=tuple(cases), span=d.span)

    # ---- pipelines ------------------------------------------------------------
    def pipeline(self, p: ast.Pipeline) -> ir.Pipeline:
        layers = []
        for layer in p.layers:
            missing_arrow = next((a for a in layer.args if self._is_layer_word(a)), None)
            if missing_arrow is not None:
                word = cast(ast.Name, missing_arrow).dotted
                self.sink.error("E017", f"missing `->` before layer `{word}`", missing_arrow.span,
                                f"write `{layer.name} ... -> {word}`: layers of a pipeline are joined by `->`")
                continue
            args = tuple(self.expr(a) for a in layer.args)
            kwargs = tuple(ir.KwArg.make(kind="kwarg", name=k.name, value=self.expr(k.value), span=k.span)
                           for k in layer.kwargs)
            node = ir.Layer.make(kind="layer", name=layer.name, args=args, kwargs=kwargs, span=layer.span)
            kind = registry.get(layer.name)
            if kind is None or kind.role != "layer":
                self.sink.error("E206", f"unknown layer `{layer.name}`", Span(layer.span.file, layer.span.line,
                                layer.span.column, layer.span.line, layer.span.column + len(layer.name)),
                                did_you_mean(layer.name, registry.names("layer")))
            else:
                self.validate(kind, node.args, node.kwargs, layer, f"layer `{layer.name}`")
            layers.append(node)
        return ir.Pipeline.make(kind="pipeline", layers=tuple(layers), span=p.span)

    def _is_layer_word(self, arg: ast.Node) -> bool:
        """A bare layer name among a layer's arguments (`dense 80 relu`)."""
        if not isinstance(arg, ast.Name) or len(arg.parts) != 1:
            return False
        word = arg.parts[0]
        kind = registry.get(word)
        return kind is not None and kind.role == "layer" and word not in self.in_scope()

    # ---- names and expressions ---------------------------------------------
    class _Scope:
        def __init__(self, owner: FileResolver, names: Iterable[str]) -> None:
            self.owner, self.names, self.saved = owner, frozenset(names), owner.params

        def __enter__(self) -> None:
            self.owner.params = self.saved | self.names

        def __exit__(self, *exc: object) -> None:
            self.owner.params = self.saved

    def scope(self, names: Iterable[str]) -> FileResolver._Scope:
        return FileResolver._Scope(self, names)

    def in_scope(self) -> list[str]:
        return [*self.symbols, *self.aliases, *self.outputs, *self.params, *BUILTIN_ROOTS]

    def name(self, n: ast.Name) -> ir.Ref:
        head, rest = n.parts[0], n.parts[1:]
        if head in self.params or head in BUILTIN_ROOTS or head in self.outputs or head in self.symbols:
            return ir.Ref.make(kind="ref", target=head, attrs=rest, span=n.span)
        if head in self.aliases:
            if not rest:
                self.sink.error("E106", f"`{head}` is an imported library, not a value", n.span,
                                f"name one of its declarations: `{head}.<name>`")
                return ir.Ref.make(kind="ref", target=head, attrs=(), span=n.span)
            self.check_member(head, rest[0], n)
            return ir.Ref.make(kind="ref", target=f"{head}.{rest[0]}", attrs=rest[1:], span=n.span)
        k = registry.get(head)
        if k is not None and not rest and k.role not in ("settings", "layer"):
            return ir.Ref.make(kind="ref", target=head, attrs=(), span=n.span)  # a bare kind: `random`
        self.sink.error("E101", f"unknown name `{n.dotted}`", Span(n.span.file, n.span.line, n.span.column,
                        n.span.line, n.span.column + len(head)), _suggest_name(head, self.in_scope()))
        return ir.Ref.make(kind="ref", target=head, attrs=rest, span=n.span)

    def check_member(self, alias: str, member: str, n: ast.Name) -> None:
        if self.library is None or alias not in self.library:
            return
        lib = self.library[alias]
        if lib.local(member) is None and member not in _outputs(lib):
            self.sink.error("E107", f"`{alias}` ({lib.file}) has no declaration `{member}`", n.span,
                            did_you_mean(member, [d.name for d in lib.named()]))

    def expr(self, e: ast.Expr) -> Any:
        if isinstance(e, ast.Number):
            return ir.Number.make(kind="number", value=e.value, span=e.span)
        if isinstance(e, ast.String):
            return ir.String.make(kind="string", value=e.value, span=e.span)
        if isinstance(e, ast.Bool):
            return ir.Bool.make(kind="bool", value=e.value, span=e.span)
        if isinstance(e, ast.Size):
            return ir.Size.make(kind="size", rows=e.rows, cols=e.cols, span=e.span)
        if isinstance(e, ast.Range):
            return ir.Range.make(kind="range", lo=e.lo.value, hi=e.hi.value, span=e.span)
        if isinstance(e, ast.ListExpr):
            return ir.List.make(kind="list", items=tuple(self.expr(x) for x in e.items), span=e.span)
        if isinstance(e, ast.Name):
            return self.name(e)
        if isinstance(e, ast.Call):
            return self.call(e)
        if isinstance(e, ast.BinOp):
            return ir.BinOp.make(kind="binop", op=e.op, left=self.expr(e.left), right=self.expr(e.right), span=e.span)
        if isinstance(e, ast.Neg):
            operand = self.expr(e.operand)
            if isinstance(operand, ir.Number):  # `-1` is the number -1, as `ir.Number(value=-1)` writes it
                return ir.Number.make(kind="number", value=-operand.value, span=e.span)
            return ir.Neg.make(kind="neg", operand=operand, span=e.span)
        raise TypeError(type(e))

    def call(self, e: ast.Call) -> ir.Call:
        args = tuple(self.expr(a) for a in e.args)
        kwargs = tuple(ir.KwArg.make(kind="kwarg", name=k.name, value=self.expr(k.value), span=k.span) for k in e.kwargs)
        parts = e.callee.parts
        head = parts[0]
        declared = False
        fn = e.callee.dotted
        if head in self.symbols or head in self.params:
            declared = True
        elif head in self.aliases and len(parts) >= 2:
            self.check_member(head, parts[1], e.callee)
            declared = True
        elif registry.get(fn) is None or registry.get(fn).role == "settings":  # type: ignore[union-attr]
            self.sink.error("E201", f"unknown kind or function `{fn}`", e.callee.span,
                            did_you_mean(fn, [*registry.names(), *self.symbols, *self.aliases]))
        seen: set[str] = set()
        for k in e.kwargs:
            if k.name in seen:
                self.sink.error("E207", f"parameter `{k.name}` is given twice", k.span, "remove one of them")
            seen.add(k.name)
        return ir.Call.make(kind="call", fn=fn, args=args, kwargs=kwargs, declared=declared, span=e.span)

    # ---- checks against the registry ---------------------------------------
    def expect_decl(self, ref: ir.Ref, node: ast.Node, kinds: tuple[str, ...], what: str) -> None:
        kind, role = self.decl_kind(ref)
        if kind in ("?", "unknown", "alias"):  # an alias alone is reported by `name`
            return
        if kind not in kinds and role not in kinds:
            self.sink.error("E106", f"`{ref.text}` is {with_article(role or kind)}, but {what} must be {with_article(kinds[0])}"
                            + "".join(f" or {k}" for k in kinds[1:]), node.span,
                            did_you_mean(ref.text, [n for n, s in self.symbols.items()
                                                    if s.kind in kinds or s.role in kinds]))

    def decl_kind(self, ref: ir.Ref) -> tuple[str, str | None]:
        head = ref.target.split(".")[0]
        if ref.target in self.symbols:
            s = self.symbols[ref.target]
            return s.kind, s.role
        if head in self.params:
            return "param", None
        if head in BUILTIN_ROOTS:
            return "builtin", None
        if ref.target in self.outputs:
            return "output", None
        if head in self.aliases:
            if "." not in ref.target:
                return "alias", None
            if self.library is None or head not in self.library:
                return "?", None
            d = self.library[head].lookup(ref.target.split(".", 1)[1])
            if d is None:
                return "unknown", None
            return d.kind, getattr(d, "role", None)
        k = registry.get(ref.target)
        if k is not None:
            return "kind", k.role
        return "unknown", None

    def to_py(self, v: Any) -> Any:
        """IR value -> the Python value a parameter schema validates."""
        if isinstance(v, (ir.Number, ir.String, ir.Bool)):
            return v.value
        if isinstance(v, ir.List):
            return [self.to_py(x) for x in v.items]
        if isinstance(v, ir.Range):
            return (v.lo, v.hi)
        if isinstance(v, ir.Size):
            return (v.rows, v.cols)
        if isinstance(v, ir.Ref):
            kind, role = self.decl_kind(v)
            if kind == "?":
                raise _Deferred()
            if kind == "let" and not v.attrs:
                if v.target in self.expanding or len(self.expanding) >= MAX_LET_CHAIN:
                    raise _Deferred()  # reported by `d_let`; no RecursionError here
                self.expanding.append(v.target)
                try:
                    return self.to_py(self._let_value(v))
                finally:
                    self.expanding.pop()
            if kind == "kind":
                return CallValue(v.target, role, (), {}, v.span)
            if kind == "dov" and len(v.attrs) == 1:
                values = self._dov_values(v.target)
                if v.attrs[0] not in values:
                    self.sink.error("E113", f"dov `{v.target}` has no value `{v.attrs[0]}`", v.span,
                                    did_you_mean(v.attrs[0], values) or "its values: " + ", ".join(values))
                return DeclRef(v.text, "dov", None, v.span)
            if kind in ("builtin", "param", "output") or v.attrs:
                return PathRef(v.text, v.span)
            if kind == "dov":
                return DeclRef(v.target, kind, role, v.span, values=self._dov_value_role(v.target))
            return DeclRef(v.target, kind, role, v.span)
        if isinstance(v, ir.Call):
            k = registry.get(v.fn)
            kw = {a.name: self.to_py(a.value) for a in v.kwargs}
            args = tuple(self.to_py(a) for a in v.args)
            if k is not None and k.name in ("rgb", "rgba") and all(isinstance(a, (int, float)) for a in args):
                kw["_color"] = tuple(float(x) for x in args) + ((1.0,) if len(args) == 3 else ())
            return CallValue(v.fn, k.role if k else ("declared" if v.declared else None), args, kw, v.span)
        if isinstance(v, (ir.BinOp, ir.Neg)):
            folded = fold_number(v)
            return folded if folded is not None else PathRef("<expression>", v.span)
        raise TypeError(type(v))

    def _dov_value_role(self, target: str) -> str | None:
        """The one role all of a dov's values have (`element`, `robot`, a task kind's
        role...), or None when they differ or some are not known here. A local dov is
        read from its syntax (it may not be resolved yet), an imported one from its IR."""
        roles: set[str | None] = set()
        if target in self.symbols:
            for item in self.symbols[target].node.items:
                v = item.name if isinstance(item, ast.Member) else getattr(item, "value", None)
                if isinstance(v, ast.Call):
                    roles.add(_call_role(v.callee.dotted))
                elif isinstance(v, ast.Name):
                    head, rest = v.parts[0], v.parts[1:]
                    dotted = head if head in self.symbols or not rest else f"{head}.{rest[0]}"
                    kind, role = self.decl_kind(ir.Ref.make(kind="ref", target=dotted, attrs=(), span=v.span))
                    roles.add(role if kind == "element" else None)
                else:
                    roles.add(None)
        else:
            head, _, member = target.partition(".")
            lib = self.library.get(head) if self.library is not None else None
            dov = lib.lookup(member) if lib is not None else None
            if lib is None or not isinstance(dov, ir.Dov):
                return None
            for x in dov.values:
                if isinstance(x.value, ir.Call):
                    roles.add(_call_role(x.value.fn))
                else:
                    d = lib.lookup(x.value.target) if isinstance(x.value, ir.Ref) else None
                    roles.add(d.role if isinstance(d, ir.Element) else None)
        return roles.pop() if len(roles) == 1 else None

    def _dov_values(self, target: str) -> list[str]:
        """Value names of a dov, local or imported (`lib.task`)."""
        if target in self.symbols:
            dov = self.symbols[target].node
            return [i.name.parts[-1] if isinstance(i, ast.Member) else i.name for i in dov.items]
        head, member = target.split(".", 1)
        assert self.library is not None
        d = self.library[head].lookup(member)
        assert isinstance(d, ir.Dov)
        return [x.name for x in d.values]

    def _let_value(self, ref: ir.Ref) -> Any:
        if ref.target in self.symbols:
            node = self.symbols[ref.target].node
            return self.expr(node.value)
        head, member = ref.target.split(".", 1)
        assert self.library is not None
        d = self.library[head].lookup(member)
        assert isinstance(d, ir.Let)
        return d.value

    def check_tree(self, v: Any, node: ast.Node, roles: tuple[str, ...], top_roles: tuple[str, ...] | None = None) -> None:
        """Check every registered call inside an expression; the outermost
        call (or bare kind) must be of `top_roles` when given."""
        if top_roles is not None:
            if isinstance(v, ir.Call) and not v.declared:
                k = registry.get(v.fn)
                if k is not None and k.role not in top_roles:
                    self.sink.error("E205", f"`{v.fn}` is {with_article(k.role)}, expected {with_article(' or '.join(top_roles))}",
                                    node.span, did_you_mean(v.fn, registry.names(*top_roles)))
                    return
        self._walk_calls(v, node, roles)

    def _walk_calls(self, v: Any, node: ast.Node, roles: tuple[str, ...]) -> None:
        if isinstance(v, ir.Call):
            assert isinstance(node, ast.Call)
            if not v.declared:
                k = registry.get(v.fn)
                if k is not None:
                    self.validate(k, v.args, v.kwargs, node, f"`{v.fn}`")
            for a, n in zip(v.args, node.args):
                self._walk_calls(a, n, roles)
            for kw, kw_node in zip(v.kwargs, node.kwargs):
                self._walk_calls(kw.value, kw_node.value, roles)
        elif isinstance(v, ir.BinOp):
            assert isinstance(node, ast.BinOp)
            self._walk_calls(v.left, node.left, roles)
            self._walk_calls(v.right, node.right, roles)
        elif isinstance(v, ir.Neg):
            assert isinstance(node, ast.Neg)
            self._walk_calls(v.operand, node.operand, roles)
        elif isinstance(v, ir.List):
            assert isinstance(node, ast.ListExpr)
            for a, n in zip(v.items, node.items):
                self._walk_calls(a, n, roles)

    def check_call(self, call: ir.Call, node: ast.Call, roles: tuple[str, ...], context: str) -> None:
        if call.declared:
            return
        k = registry.get(call.fn)
        if k is None:
            return  # already reported by `call`
        if k.role not in roles:
            self.sink.error("E205", f"`{call.fn}` is {with_article(k.role)}, but {context} needs {with_article(' or '.join(roles))}",
                            node.callee.span, did_you_mean(call.fn, registry.names(*roles)))
            return
        self._walk_calls(call, node, roles)

    def validate(self, kind: registry.Kind, args: Sequence[Any], kwargs: Sequence[ir.KwArg],
                 node: ast.Call | ast.Layer, what: str) -> None:
        """Validate one call's arguments against its kind's schema."""
        arg_nodes = list(node.args)
        kw_nodes = {k.name: k for k in node.kwargs}
        if len(args) > len(kind.positional):
            extra = arg_nodes[len(kind.positional)]
            takes = ", ".join(kind.positional) if kind.positional else "none"
            self.sink.error("E208", f"{what} takes {len(kind.positional)} positional argument(s) ({takes}), "
                            f"found {len(args)}", extra.span, "name the others: `name = value`")
            return
        spans: dict[str, Span] = {}
        try:
            data: dict[str, Any] = {}
            for name, a, n in zip(kind.positional, args, arg_nodes):
                data[name] = self.to_py(a)
                spans[name] = n.span
            for k in kwargs:
                if k.name in data and k.name in kind.positional[:len(args)]:  # name twice: see `call`
                    self.sink.error("E207", f"parameter `{k.name}` of {what} is given twice", kw_nodes[k.name].span,
                                    "give it either by position or by name")
                data[k.name] = self.to_py(k.value)
                spans[k.name] = kw_nodes[k.name].span if k.name in kw_nodes else node.span
        except _Deferred:
            return
        self._validate_schema(kind.schema, data, spans, node.span, what, "parameter")

    def _validate_schema(self, schema: type[registry.Params], data: dict[str, Any], spans: dict[str, Span],
                         whole: Span, what: str, noun: str) -> None:
        """`noun`: what the diagnostics call an entry (a call's "parameter", a block's "setting")."""
        try:
            model = schema.model_validate(data)
        except ValidationError as err:
            self._report(err, schema, spans, whole, what, noun)
            return
        self._warn_no_effect(model, data, spans, whole, what, noun)

    def _warn_no_effect(self, model: registry.Params, given: dict[str, Any], spans: dict[str, Span], whole: Span,
                        what: str, noun: str) -> None:
        """W209 for each entry in `given` that the model's other values make meaningless."""
        for param, why in model.no_effect().items():
            if param in given:
                self.sink.items.append(Diagnostic("W209", f"{noun} `{param}` of {what} has no effect: {why}",
                                                  spans.get(param, whole), "delete it", severity="warning"))

    def settings(self, items: Sequence[ast.Setting], block: str, owner: ast.Node, partial: bool = False,
                 inherited: Sequence[ir.Setting] = ()) -> tuple[ir.Setting, ...]:
        out = []
        seen: dict[str, ast.Setting] = {}
        for s in items:
            if s.name in seen:
                self.sink.error("E102", f"setting `{s.name}` is given twice", s.span,
                                f"the first is at line {seen[s.name].span.line}; keep one")
            seen[s.name] = s
            value = self.expr(s.value)
            self._walk_calls(value, s.value, ())
            out.append(ir.Setting.make(kind="setting", name=s.name, value=value, span=s.span))
        kind = registry.get(f"{block}:settings")
        if kind is None:
            return tuple(out)
        data: dict[str, Any] = {}
        spans: dict[str, Span] = {}
        try:
            for s, node in zip(out, items):
                data[s.name] = self.to_py(s.value)
                spans[s.name] = node.span
        except _Deferred:
            return tuple(out)
        if partial:
            # A budget overrides some settings of its block (`inherited`): required settings
            # neither gives get a stand-in, and only errors and warnings in what it sets are reported.
            schema = kind.schema
            what = f"a `budget` in `{block}`"
            stand_ins = {n: _STAND_IN for n, f in schema.model_fields.items() if f.is_required()}
            try:
                base = {s.name: self.to_py(s.value) for s in inherited}
            except _Deferred:
                base = {}
            try:
                model = schema.model_validate({**stand_ins, **base, **data})
            except ValidationError as err:
                self._report(err, schema, spans, owner.span, what, "setting", only=set(data))
                return tuple(out)
            self._warn_no_effect(model, data, spans, owner.span, what, "setting")
            return tuple(out)
        self._validate_schema(kind.schema, data, spans, owner.span, f"`{block}`", "setting")
        return tuple(out)

    def _report(self, err: ValidationError, schema: type[registry.Params], spans: dict[str, Span], whole: Span,
                what: str, noun: str, only: set[str] | None = None) -> None:
        """One diagnostic per parameter with errors (of those in `only`, and unknown ones, when given)."""
        by_param: dict[str, list[Any]] = {}
        for e in err.errors():
            loc = str(e["loc"][0]) if e["loc"] else ""
            if only is None or loc in only or e["type"] == "extra_forbidden":
                by_param.setdefault(loc, []).append(e)
        for param, errs in by_param.items():
            if param and all(_names_nothing(e.get("input")) for e in errs):
                continue  # E101 has said so, with a suggestion; its type error would only repeat it
            self.sink.items.append(_param_diagnostic(schema, param, errs, spans.get(param, whole), what, noun))


# The roles whose kinds a spec writes as bare names, not calls: `init = scratch`, `random`.
BARE_ROLES = ("init", "baseline")


def _suggest_name(name: str, in_scope: list[str]) -> str | None:
    """E101's hint: the names in scope, and the kinds written bare (`init = composed`,
    `baselines = [random]`) where one is closer than anything in scope."""
    local = difflib.get_close_matches(name, sorted(set(in_scope)), n=1, cutoff=0.6)
    best = difflib.SequenceMatcher(None, name, local[0]).ratio() if local else 0.0
    bare = [n for n in registry.names(*BARE_ROLES) if difflib.SequenceMatcher(None, name, n).ratio() > best]
    return did_you_mean(name, [*in_scope, *bare])


def _call_role(fn: str) -> str | None:
    """The registered role of a kind (`block` -> element, `planar_arm` -> robot), or None."""
    k = registry.get(fn)
    return k.role if k is not None else None


def _names_nothing(v: Any) -> bool:
    """Whether a parameter's value is, or lists, a name that is bound to nothing (reported as E101)."""
    if isinstance(v, DeclRef):
        return v.decl_kind == "unknown"
    if isinstance(v, (list, tuple)):
        return any(_names_nothing(x) for x in v)
    return False


def fold_number(v: Any) -> int | float | None:
    """The value of a constant numeric expression (`-1`, `2 * 0.4`), else None."""
    if isinstance(v, ir.Number):
        return v.value
    if isinstance(v, ir.Neg):
        x = fold_number(v.operand)
        return -x if x is not None else None
    if isinstance(v, ir.BinOp):
        a, b = fold_number(v.left), fold_number(v.right)
        if a is None or b is None or (v.op == "/" and b == 0):
            return None
        return ir.BINARY_OPS[v.op](a, b)  # type: ignore[no-any-return]
    return None


_STAND_IN = object()


def _param_diagnostic(schema: type[registry.Params], param: str, errs: list[Any], span: Span, what: str,
                      noun: str) -> Diagnostic:
    first = errs[0]
    fields = schema.model_fields
    if first["type"] == "extra_forbidden":
        hint = did_you_mean(param, fields)
        known = f"takes: {', '.join(f'`{n}`' for n in fields)}" if fields else f"takes no {noun}s"
        return Diagnostic("E202", f"unknown {noun} `{param}` for {what}", span, hint or f"{what} {known}")
    if first["type"] == "missing":
        return Diagnostic("E203", f"{what} is missing required {noun} `{param}`", span,
                          f"add `{param} = ...`")
    msgs = []
    for e in errs:
        m = str(e["msg"])
        if e["type"] == "value_error":  # a validator's own sentence, kept as written
            m = m.removeprefix("Value error, ")
        elif not m.startswith("expected"):
            m = _pydantic_words(e)
        if m not in msgs:
            msgs.append(m)
    if not param:  # a rule across parameters (a model validator): no one parameter is at fault
        return Diagnostic("E204", f"{what}: {'; '.join(msgs)}", span, None)
    found = describe(first.get("input"))
    if len(msgs) == 1:
        message = f"{noun} `{param}` of {what}: {msgs[0]}"
        if "found" not in msgs[0]:
            message += f", found {found}"
        return Diagnostic("E204", message, span, None)
    return Diagnostic("E204", f"{noun} `{param}` of {what} does not accept {found}", span,
                      "it accepts: " + "; or ".join(m.split(", found")[0] for m in msgs))


def _pydantic_words(e: Any) -> str:
    t = e["type"]
    words = {
        "int_type": "expected a whole number", "int_from_float": "expected a whole number",
        "float_type": "expected a number", "float_parsing": "expected a number",
        "bool_type": "expected `true` or `false`", "string_type": "expected a string",
        "list_type": "expected a list `[...]`", "tuple_type": "expected a list `[...]`",
        "literal_error": "expected " + str(e.get("ctx", {}).get("expected", "one of the listed words")),
        "greater_than_equal": f"expected at least {e.get('ctx', {}).get('ge')}",
        "less_than_equal": f"expected at most {e.get('ctx', {}).get('le')}",
        "greater_than": f"expected more than {e.get('ctx', {}).get('gt')}",
        "less_than": f"expected less than {e.get('ctx', {}).get('lt')}",
        "too_short": "list is too short", "too_long": "list is too long",
        "is_instance_of": "expected a value of another type",
    }
    return words.get(t, str(e["msg"]).lower())


def _outputs(spec: ir.Spec) -> set[str]:
    return {d.output for d in spec.decls if isinstance(d, ir.Module)}


def _pattern(p: ast.WorldPattern) -> ir.WorldPattern:
    return ir.WorldPattern.make(kind="world_pattern", parts=p.parts, span=p.span)


def import_alias(path: str) -> str:
    """The default namespace of an import: the file's stem (`lib/arms.compo` -> `arms`)."""
    return Path(path).stem


# ---- whole-file and multi-file entry points ------------------------------------
def resolve_source(src: ast.SourceFile, library: dict[str, ir.Spec] | None = None) -> ir.Spec:
    r = FileResolver(src, library)
    spec = r.run()
    r.sink.raise_if_any(ResolveError)
    return spec


@dataclass
class Loader:
    """Loads a spec and its imports; each file once; reports cycles and escapes."""

    lib_paths: list[Path] = field(default_factory=list)
    sources: SourceMap = field(default_factory=SourceMap)
    cache: dict[Path, ir.Spec] = field(default_factory=dict)
    failed: set[Path] = field(default_factory=set)
    diagnostics: list[Diagnostic] = field(default_factory=list)
    roots: list[Path] = field(default_factory=list)

    @property
    def errors(self) -> list[Diagnostic]:
        """The diagnostics that fail a load (the rest are warnings)."""
        return [d for d in self.diagnostics if d.severity == "error"]

    def load(self, path: Path) -> ir.Spec | None:
        path = path.resolve()
        project = find_project_root(path)
        self.roots = [project, *[p.resolve() for p in self.lib_paths], *project_lib_paths(project)]
        return self._load(path, stack=[], chain=())

    def _load(self, path: Path, stack: list[Path], chain: tuple[Span, ...]) -> ir.Spec | None:
        if path in self.cache:
            return self.cache[path]
        if path in self.failed:
            return None
        display = _display(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            self.diagnostics.append(Diagnostic("E103", f"cannot read {display}: {getattr(e, 'strerror', None) or e}",
                                               chain[-1] if chain else None, None, chain=chain[:-1]))
            self.failed.add(path)
            return None
        self.sources.add(display, text)
        try:
            src = json_source_file(text, display) if path.suffix == ".json" else parse_source(text, display)
        except CompoError as e:
            self.diagnostics.extend(_chained(e.diagnostics, chain))
            self.failed.add(path)
            return None
        library: dict[str, ir.Spec] = {}
        for d in src.decls:
            if not isinstance(d, ast.Import):
                continue
            target = self.find(d, path)
            if target is None:
                continue
            if target in stack or target == path:
                cycle = [*stack[stack.index(target):], path, target] if target in stack else [path, target]
                text_chain = " -> ".join(_display(p) for p in cycle)
                self.diagnostics.append(Diagnostic("E104", f"import cycle: {text_chain}", d.span,
                                                   "move what both files need into a third file and import that",
                                                   chain=chain))
                continue
            if len(stack) + 1 >= MAX_IMPORT_DEPTH:
                self.diagnostics.append(Diagnostic("E052", f"imports nested more than {MAX_IMPORT_DEPTH} deep",
                                                   d.span, "flatten the library structure", chain=chain))
                continue
            lib = self._load(target, [*stack, path], (*chain, d.span))
            if lib is not None:
                library[d.alias or import_alias(d.path)] = lib
        r = FileResolver(src, library)
        spec = r.run()
        # Imports that failed to load leave their names unknown; don't cascade.
        missing = {d.alias or import_alias(d.path) for d in src.decls if isinstance(d, ast.Import)} - set(library)
        errors = list(dict.fromkeys(x for x in r.sink.items if not _mentions_alias(x, missing)))
        self.diagnostics.extend(_chained(errors, chain))
        if any(x.severity == "error" for x in errors):
            self.failed.add(path)
            return None
        self.cache[path] = spec
        return spec

    def find(self, d: ast.Import, importer: Path) -> Path | None:
        rel = Path(d.path)
        if rel.suffix != ".compo":
            rel = rel.with_suffix(".compo") if not rel.suffix else rel
        if rel.is_absolute():
            self.diagnostics.append(Diagnostic("E105", f"import path \"{d.path}\" is absolute", d.span,
                                               "import relative to this file or to a library folder (--lib)"))
            return None
        candidates = [(importer.parent / rel).resolve()] + [(root / rel).resolve() for root in self.roots[1:]]
        for c in candidates:
            if c.is_file():
                if not any(_under(c, root) for root in self.roots):
                    self.diagnostics.append(_escape(d, c, self.roots))
                    return None
                return c
        searched = ", ".join(_display(c.parent) for c in candidates)
        self.diagnostics.append(Diagnostic("E103", f"cannot find \"{d.path}\" (looked in {searched})", d.span,
                                           "check the path, or add a library folder with --lib / COMPODSL_PATH"))
        return None


def _escape(d: ast.Import, target: Path, roots: list[Path]) -> Diagnostic:
    """E105 for an import of `target`, outside `roots` (the project first): which folders an
    import may reach, why those, and what to change."""
    marked = (roots[0] / PROJECT_FILE).is_file()
    project = _folder(roots[0])
    where = (f"the project ({project}, marked by its {PROJECT_FILE})" if marked else
             f"the spec's own folder ({project}: no {PROJECT_FILE} above it marks a project)")
    if len(roots) > 1:
        where += " and the library folders (" + ", ".join(_folder(r) for r in roots[1:]) + ")"
    if marked:
        hint = (f"move the library inside the project, or add its folder ({_folder(target.parent)}) "
                "with --lib / COMPODSL_PATH or the [library] path of the project's " + PROJECT_FILE)
    else:
        hint = (f"put a {PROJECT_FILE} in a folder above both files to make it the project, or add the "
                f"library's folder ({_folder(target.parent)}) with --lib / COMPODSL_PATH")
    return Diagnostic("E105", f"import \"{d.path}\" leaves {where}", d.span, hint)


def _folder(path: Path) -> str:
    shown = _display(path)
    return "the current folder" if shown == "." else shown


def json_source_file(text: str, file: str) -> ast.SourceFile:
    """A JSON spec (`compodsl.jsonio`) as the AST its DSL text parses to."""
    from compodsl.jsonio import json_source_file as from_json

    return from_json(text, file)


def _mentions_alias(d: Diagnostic, aliases: set[str]) -> bool:
    return d.code in ("E101", "E107") and any(f"`{a}." in d.message or f"`{a}`" in d.message for a in aliases)


def _chained(diags: Iterable[Diagnostic], chain: tuple[Span, ...]) -> list[Diagnostic]:
    if not chain:
        return list(diags)
    return [Diagnostic(d.code, d.message, d.span, d.hint, d.severity, chain + d.chain) for d in diags]


def _under(path: Path, root: Path) -> bool:
    try:
        path.relative_to(root)
        return True
    except ValueError:
        return False


def _display(path: Path) -> str:
    try:
        return os.path.relpath(path)
    except ValueError:
        return str(path)


def find_project_root(path: Path) -> Path:
    """The nearest folder above `path` holding a compodsl.toml, else its folder."""
    for parent in path.parents:
        if (parent / PROJECT_FILE).is_file():
            return parent
    return path.parent


def project_lib_paths(root: Path) -> list[Path]:
    f = root / PROJECT_FILE
    if not f.is_file():
        return []
    try:
        data = tomllib.loads(f.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError):
        return []
    return [(root / p).resolve() for p in data.get("library", {}).get("path", [])]


def env_lib_paths() -> list[Path]:
    raw = os.environ.get("COMPODSL_PATH", "")
    return [Path(p) for p in raw.split(os.pathsep) if p]
