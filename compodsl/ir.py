"""The IR: resolved, frozen pydantic v2 models with `kind` discriminators.

Produced by `compodsl.resolve` from the AST, or validated from JSON. Names are
bound: a `Ref` holds the dotted path to a declaration (`arms.arm3` means the
declaration `arm3` of the file imported as `arms`), and a thing shared by many
worlds is one node referenced by that path, never a copy. Spans are carried for
diagnostics but excluded from equality and from JSON, so `parse(format(x))`
equals `x` whatever the layout.

Edit nodes with `model_copy(update=...)`.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Iterator
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr

from compodsl.spans import Span


class Node(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    span: Span | None = Field(default=None, exclude=True, repr=False)

    def __eq__(self, other: object) -> bool:
        if type(self) is not type(other):
            return NotImplemented
        d, o = self.__dict__, other.__dict__
        return all(d[k] == o[k] for k in d if k != "span")

    def __hash__(self) -> int:
        return hash((type(self).__name__,) + tuple(_hashable(v) for k, v in self.__dict__.items() if k != "span"))

    @classmethod
    def make(cls, **fields: Any) -> Any:
        """Build without validation (the resolver's inputs are already typed).

        What `model_construct` does, with the field order and defaults worked
        out once per class: the resolver makes one node per AST node, and
        pydantic's general path (aliases, factories) dominated its cost."""
        plan = _MAKE_PLANS.get(cls)
        if plan is None:
            plan = _MAKE_PLANS[cls] = _make_plan(cls)
        if plan is _NO_PLAN:
            return cls.model_construct(**fields)
        names, defaults = plan
        node = cls.__new__(cls)
        _set(node, "__dict__", {n: fields[n] if n in fields else defaults[n] for n in names})
        _set(node, "__pydantic_fields_set__", set(fields))
        _set(node, "__pydantic_extra__", None)
        _set(node, "__pydantic_private__", None)
        return node


_set = object.__setattr__
_NO_PLAN: tuple[tuple[str, ...], dict[str, Any]] = ((), {})
_MAKE_PLANS: dict[type, tuple[tuple[str, ...], dict[str, Any]]] = {}


def _make_plan(cls: type[Node]) -> tuple[tuple[str, ...], dict[str, Any]]:
    fields = cls.model_fields
    if cls.__pydantic_post_init__ or any(
        f.default_factory is not None or f.alias or f.validation_alias for f in fields.values()
    ):
        return _NO_PLAN
    return tuple(fields), {n: f.default for n, f in fields.items() if not f.is_required()}


def _hashable(v: Any) -> Any:
    if isinstance(v, dict):
        return tuple(sorted((k, _hashable(x)) for k, x in v.items()))
    if isinstance(v, list):
        return tuple(_hashable(x) for x in v)
    return v


# ---- values ----------------------------------------------------------------
class Number(Node):
    kind: Literal["number"] = "number"
    value: int | float


class String(Node):
    kind: Literal["string"] = "string"
    value: str


class Bool(Node):
    kind: Literal["bool"] = "bool"
    value: bool


class Size(Node):
    kind: Literal["size"] = "size"
    rows: int
    cols: int


class Range(Node):
    kind: Literal["range"] = "range"
    lo: int | float
    hi: int | float


class Ref(Node):
    """A bound name: `target` is the dotted path of a declaration or builtin
    root (`obs`, `ref`, `demo`, a parameter); `attrs` are fields read off it."""

    kind: Literal["ref"] = "ref"
    target: str
    attrs: tuple[str, ...] = ()

    @property
    def text(self) -> str:
        return ".".join((self.target,) + self.attrs)


class List(Node):
    kind: Literal["list"] = "list"
    items: tuple[Value, ...] = ()


class KwArg(Node):
    kind: Literal["kwarg"] = "kwarg"
    name: str
    value: Value


class Call(Node):
    """`fn(args, name = value)`: `fn` is a registered function or kind
    (`planar_arm`, `reach`, `adam`) or a Ref to an embedding or skill."""

    kind: Literal["call"] = "call"
    fn: str
    args: tuple[Value, ...] = ()
    kwargs: tuple[KwArg, ...] = ()
    # True when `fn` names a declaration (embedding, skill) rather than a kind.
    declared: bool = False

    def kwarg(self, name: str) -> Value | None:
        for k in self.kwargs:
            if k.name == name:
                return k.value
        return None


class BinOp(Node):
    kind: Literal["binop"] = "binop"
    op: Literal["+", "-", "*", "/"]
    left: Value
    right: Value


# What each binary operator computes, for every stage that evaluates one
# (constant folding, embedding arithmetic on tensors, cost expressions).
BINARY_OPS: dict[str, Callable[[Any, Any], Any]] = {
    "+": operator.add, "-": operator.sub, "*": operator.mul, "/": operator.truediv}


class Neg(Node):
    kind: Literal["neg"] = "neg"
    operand: Value


Value = Annotated[
    Union[Number, String, Bool, Size, Range, Ref, List, Call, BinOp, Neg],
    Field(discriminator="kind"),
]


def calls(v: Node) -> Iterator[Call]:
    """Every call in an expression, outermost first (through arguments, operands and lists)."""
    if isinstance(v, Call):
        yield v
        for a in v.args:
            yield from calls(a)
        for k in v.kwargs:
            yield from calls(k.value)
    elif isinstance(v, BinOp):
        yield from calls(v.left)
        yield from calls(v.right)
    elif isinstance(v, Neg):
        yield from calls(v.operand)
    elif isinstance(v, List):
        for x in v.items:
            yield from calls(x)


# ---- block parts ---------------------------------------------------------------
class Setting(Node):
    kind: Literal["setting"] = "setting"
    name: str
    value: Value


class SplitField(Node):
    """An observation field or cost term, marked intrinsic (robot) or extrinsic (task)."""

    kind: Literal["field"] = "field"
    side: Literal["intrinsic", "extrinsic"]
    name: str
    value: Value


class DovValue(Node):
    kind: Literal["dov_value"] = "dov_value"
    name: str
    value: Value


class WorldPattern(Node):
    kind: Literal["world_pattern"] = "world_pattern"
    parts: tuple[str, ...]

    @property
    def text(self) -> str:
        return "/".join(self.parts)

    def matches(self, values: tuple[str, ...]) -> bool:
        return len(values) == len(self.parts) and all(p in ("*", v) for p, v in zip(self.parts, values))


class Layer(Node):
    kind: Literal["layer"] = "layer"
    name: str
    args: tuple[Value, ...] = ()
    kwargs: tuple[KwArg, ...] = ()


class Pipeline(Node):
    kind: Literal["pipeline"] = "pipeline"
    layers: tuple[Layer, ...]


class Predicate(Node):
    kind: Literal["predicate"] = "predicate"
    expr: Value
    change: Literal["increases", "decreases", "unchanged"] | None = None


class Budget(Node):
    kind: Literal["budget"] = "budget"
    name: str
    settings: tuple[Setting, ...] = ()


class Case(Node):
    kind: Literal["case"] = "case"
    name: str
    value: Value


# ---- declarations ----------------------------------------------------------------
class Import(Node):
    kind: Literal["import"] = "import"
    path: str
    alias: str


class Let(Node):
    kind: Literal["let"] = "let"
    name: str
    value: Value


class Element(Node):
    """A robot, scene element or camera: a registered kind with parameters."""

    kind: Literal["element"] = "element"
    role: Literal["robot", "element", "camera"]
    name: str
    value: Call


class Scene(Node):
    kind: Literal["scene"] = "scene"
    name: str
    members: tuple[Ref, ...] = ()
    settings: tuple[Setting, ...] = ()


class Observation(Node):
    kind: Literal["observation"] = "observation"
    name: str
    fields: tuple[SplitField, ...] = ()


class Cost(Node):
    kind: Literal["cost"] = "cost"
    name: str
    terms: tuple[SplitField, ...] = ()


class Dov(Node):
    kind: Literal["dov"] = "dov"
    name: str
    values: tuple[DovValue, ...] = ()


class Universe(Node):
    kind: Literal["universe"] = "universe"
    name: str
    dovs: tuple[Ref, ...]
    settings: tuple[Setting, ...] = ()
    holdout: tuple[WorldPattern, ...] = ()
    train: tuple[WorldPattern, ...] = ()


class Arch(Node):
    kind: Literal["arch"] = "arch"
    name: str
    params: tuple[str, ...] = ()
    pipeline: Pipeline


class Module(Node):
    """A module family: one network per value of `dov` (or one shared network
    when `dov` is None), fed `inputs`, producing `output`."""

    kind: Literal["module"] = "module"
    name: str
    dov: Ref | None = None
    inputs: tuple[Value, ...] = ()
    output: str
    pipeline: Pipeline | None = None
    arch: Ref | None = None


class Embedding(Node):
    kind: Literal["embedding"] = "embedding"
    name: str
    params: tuple[str, ...] = ()
    pipeline: Pipeline | None = None
    arch: Ref | None = None


class Attention(Node):
    kind: Literal["attention"] = "attention"
    name: str
    dov: Ref | None = None
    settings: tuple[Setting, ...] = ()


class Constraint(Node):
    """`lhs ~ rhs` enforced by `loss` (npairs, triplet, pair)."""

    kind: Literal["constraint"] = "constraint"
    name: str
    lhs: Value
    rhs: Value
    loss: Value


class Skill(Node):
    kind: Literal["skill"] = "skill"
    name: str
    params: tuple[str, ...] | None = None
    success: tuple[Predicate, ...] = ()
    settings: tuple[Setting, ...] = ()


class Rule(Node):
    kind: Literal["rule"] = "rule"
    name: str
    settings: tuple[Setting, ...] = ()


class Tasks(Node):
    """A task family: a fixed sequence of skills, or sequences sampled from a
    pool with a length range, with or without replacement."""

    kind: Literal["tasks"] = "tasks"
    name: str
    items: tuple[Value, ...]
    sample: bool = False
    length: Range | None = None
    replacement: bool | None = None
    settings: tuple[Setting, ...] = ()


class Train(Node):
    kind: Literal["train"] = "train"
    name: str | None = None
    settings: tuple[Setting, ...] = ()
    budgets: tuple[Budget, ...] = ()
    cases: tuple[Case, ...] = ()


class Evaluate(Node):
    kind: Literal["evaluate"] = "evaluate"
    name: str | None = None
    settings: tuple[Setting, ...] = ()
    budgets: tuple[Budget, ...] = ()
    cases: tuple[Case, ...] = ()


def run_settings(block: Train | Evaluate) -> Iterator[Setting]:
    """A run block's settings: its own, then its budgets'."""
    yield from block.settings
    for b in block.budgets:
        yield from b.settings


def budget_named(block: Train | Evaluate, name: str | None) -> Budget | None:
    """The run block's budget of that name, if it has one."""
    return next((b for b in block.budgets if b.name == name), None)


def at_budget(block: Train | Evaluate, budget: Budget | None) -> dict[str, Setting]:
    """A run block's settings by name, the budget's (if any) overriding the block's own."""
    settings = {s.name: s for s in block.settings}
    if budget is not None:
        settings.update({s.name: s for s in budget.settings})
    return settings


def listed_strings(block: Train | Evaluate, name: str) -> Iterator[String]:
    """The strings of a run block's list setting `name` (`after`, `runs`, `worlds`), in the
    block's own settings and then its budgets'."""
    for s in run_settings(block):
        if s.name == name and isinstance(s.value, List):
            yield from (item for item in s.value.items if isinstance(item, String))


Decl = Annotated[
    Union[
        Import, Let, Element, Scene, Observation, Cost, Dov, Universe, Arch, Module,
        Embedding, Attention, Constraint, Skill, Rule, Tasks, Train, Evaluate,
    ],
    Field(discriminator="kind"),
]

NamedDecl = Union[
    Let, Element, Scene, Observation, Cost, Dov, Universe, Arch, Module,
    Embedding, Attention, Constraint, Skill, Rule, Tasks,
]


class Spec(Node):
    """One file's IR. After `compodsl.load`, `library` maps each import alias
    to the imported file's Spec (a file imported twice is one object)."""

    kind: Literal["spec"] = "spec"
    version: Literal[1] = 1
    file: str = Field(default="<string>", exclude=True)
    decls: tuple[Decl, ...] = ()
    library: dict[str, Spec] = Field(default_factory=dict, exclude=True)
    _names: tuple[tuple[Decl, ...], dict[str, NamedDecl]] | None = PrivateAttr(default=None)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Spec):
            return NotImplemented
        return self.version == other.version and self.decls == other.decls

    __hash__ = Node.__hash__

    @property
    def imports(self) -> tuple[Import, ...]:
        return tuple(d for d in self.decls if isinstance(d, Import))

    def named(self) -> Iterator[NamedDecl]:
        for d in self.decls:
            if not isinstance(d, (Import, Train, Evaluate)):
                yield d

    def local(self, name: str) -> NamedDecl | None:
        """The first declaration of that name in this file, through an index built
        once per `decls` tuple (a scan per lookup made per-value lookups, such as
        shape inference reading each of 1,000 tasks, quadratic)."""
        index = self._names
        if index is None or index[0] is not self.decls:  # built, or rebuilt after a model_copy
            names: dict[str, NamedDecl] = {}
            for d in self.named():
                names.setdefault(d.name, d)
            index = self._names = (self.decls, names)
        return index[1].get(name)

    def lookup(self, path: str) -> NamedDecl | None:
        """The declaration a dotted path names, following import aliases."""
        head, _, rest = path.partition(".")
        if rest and head in self.library:
            return self.library[head].lookup(rest)
        return self.local(path)

    def of_kind(self, cls: type[Any]) -> list[Any]:
        return [d for d in self.decls if isinstance(d, cls)]
