"""Surface AST: mirrors the syntax one to one and carries a span on every node.

Built only by `compodsl.parser.BuildAst` (a lark Transformer). Nothing here is
resolved: names are the dotted words the user wrote. The formatter prints this
tree; the resolver turns it into the IR (`compodsl.ir`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Union

from compodsl.spans import Span


@dataclass(frozen=True, slots=True)
class Node:
    span: Span


# ---- expressions --------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Number(Node):
    text: str

    @property
    def value(self) -> int | float:
        t = self.text
        return int(t) if t.isdigit() else float(t)


@dataclass(frozen=True, slots=True)
class String(Node):
    value: str


@dataclass(frozen=True, slots=True)
class Bool(Node):
    value: bool


@dataclass(frozen=True, slots=True)
class Size(Node):
    rows: int
    cols: int


@dataclass(frozen=True, slots=True)
class ListExpr(Node):
    items: tuple[Expr, ...]


@dataclass(frozen=True, slots=True)
class Range(Node):
    lo: Number
    hi: Number


@dataclass(frozen=True, slots=True)
class Name(Node):
    parts: tuple[str, ...]

    @property
    def dotted(self) -> str:
        return ".".join(self.parts)


@dataclass(frozen=True, slots=True)
class KwArg(Node):
    name: str
    value: Expr


@dataclass(frozen=True, slots=True)
class Call(Node):
    callee: Name
    args: tuple[Expr, ...]
    kwargs: tuple[KwArg, ...]


@dataclass(frozen=True, slots=True)
class BinOp(Node):
    op: str
    left: Expr
    right: Expr


@dataclass(frozen=True, slots=True)
class Neg(Node):
    operand: Expr


Expr = Union[Number, String, Bool, Size, ListExpr, Range, Name, Call, BinOp, Neg]


# ---- statements inside blocks ------------------------------------------------
@dataclass(frozen=True, slots=True)
class Setting(Node):
    name: str
    value: Expr


@dataclass(frozen=True, slots=True)
class Member(Node):
    """A bare name inside a scene or dov body: `arms.arm3`."""

    name: Name


@dataclass(frozen=True, slots=True)
class SplitField(Node):
    side: str  # "intrinsic" | "extrinsic"
    name: str
    value: Expr


@dataclass(frozen=True, slots=True)
class WorldPattern(Node):
    parts: tuple[str, ...]  # "*" matches any value

    @property
    def text(self) -> str:
        return "/".join(self.parts)


@dataclass(frozen=True, slots=True)
class Holdout(Node):
    patterns: tuple[WorldPattern, ...]


@dataclass(frozen=True, slots=True)
class TrainWorlds(Node):
    patterns: tuple[WorldPattern, ...]


@dataclass(frozen=True, slots=True)
class Layer(Node):
    name: str
    args: tuple[Expr, ...]
    kwargs: tuple[KwArg, ...]


@dataclass(frozen=True, slots=True)
class Pipeline(Node):
    layers: tuple[Layer, ...]


@dataclass(frozen=True, slots=True)
class ArchUse(Node):
    arch: Name


@dataclass(frozen=True, slots=True)
class Predicate(Node):
    expr: Expr
    change: str | None  # "increases" | "decreases" | "unchanged"


@dataclass(frozen=True, slots=True)
class Success(Node):
    predicates: tuple[Predicate, ...]


@dataclass(frozen=True, slots=True)
class Sample(Node):
    items: ListExpr
    length: Range
    replacement: bool | None


@dataclass(frozen=True, slots=True)
class Budget(Node):
    name: str
    settings: tuple[Setting, ...]


@dataclass(frozen=True, slots=True)
class Case(Node):
    name: str
    value: Expr


# ---- declarations ------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Import(Node):
    path: str
    alias: str | None


@dataclass(frozen=True, slots=True)
class Let(Node):
    name: str
    value: Expr


@dataclass(frozen=True, slots=True)
class Element(Node):
    role: str  # "robot" | "element" | "camera"
    name: str
    value: Call


@dataclass(frozen=True, slots=True)
class Scene(Node):
    name: str
    items: tuple[Member | Setting, ...]


@dataclass(frozen=True, slots=True)
class Observation(Node):
    name: str
    fields: tuple[SplitField, ...]


@dataclass(frozen=True, slots=True)
class Cost(Node):
    name: str
    terms: tuple[SplitField, ...]


@dataclass(frozen=True, slots=True)
class Dov(Node):
    name: str
    items: tuple[Member | Setting, ...]


@dataclass(frozen=True, slots=True)
class Universe(Node):
    name: str
    dovs: tuple[Name, ...]
    items: tuple[Setting | Holdout | TrainWorlds, ...]


@dataclass(frozen=True, slots=True)
class Arch(Node):
    name: str
    params: tuple[str, ...]
    pipeline: Pipeline


@dataclass(frozen=True, slots=True)
class Module(Node):
    name: str
    dov: Name | None
    inputs: tuple[Expr, ...]
    output: str
    body: Pipeline | ArchUse


@dataclass(frozen=True, slots=True)
class Embedding(Node):
    name: str
    params: tuple[str, ...]
    body: Pipeline | ArchUse


@dataclass(frozen=True, slots=True)
class Attention(Node):
    name: str
    dov: Name | None
    settings: tuple[Setting, ...]


@dataclass(frozen=True, slots=True)
class Constraint(Node):
    name: str
    lhs: Expr
    rhs: Expr
    loss: Expr


@dataclass(frozen=True, slots=True)
class Skill(Node):
    name: str
    params: tuple[str, ...] | None
    items: tuple[Setting | Success, ...]


@dataclass(frozen=True, slots=True)
class Rule(Node):
    name: str
    settings: tuple[Setting, ...]


@dataclass(frozen=True, slots=True)
class Tasks(Node):
    name: str
    family: ListExpr | Sample
    settings: tuple[Setting, ...]


@dataclass(frozen=True, slots=True)
class Run(Node):
    """A `train` or `evaluate` block."""

    block: str  # "train" | "evaluate"
    name: str | None
    items: tuple[Setting | Budget | Case, ...]


Decl = Union[
    Import, Let, Element, Scene, Observation, Cost, Dov, Universe, Arch, Module,
    Embedding, Attention, Constraint, Skill, Rule, Tasks, Run,
]


@dataclass(frozen=True, slots=True)
class Comment:
    line: int
    column: int
    text: str
    own_line: bool  # nothing but whitespace before it on its line


@dataclass(frozen=True, slots=True)
class SourceFile(Node):
    version: int
    decls: tuple[Decl, ...]
    comments: tuple[Comment, ...]
