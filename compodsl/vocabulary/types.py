"""Python values that parameter schemas receive, and annotated field types.

The resolver converts IR values before validating a call: numbers, strings,
lists stay plain; a `let` is inlined; a nested call becomes a `CallValue`; a
name of a declaration becomes a `DeclRef`; a builtin path such as `obs.ee`
becomes a `PathRef`. Field types below turn those into checked values.

Schemas write `Decl("scene")` / `Role("expert")` in annotations: a call that
pydantic evaluates to an `Annotated` type but mypy cannot read as one, so the
schema modules disable mypy's `valid-type` check (their fields are Any to it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any

from pydantic import AfterValidator, BeforeValidator

from compodsl.spans import Span


@dataclass(frozen=True)
class DeclRef:
    target: str  # dotted path as written, bound
    decl_kind: str  # ir kind of the declaration: "element", "scene", "skill"...
    role: str | None = None  # for elements: robot / element / camera
    span: Span | None = field(default=None, compare=False)
    values: str | None = field(default=None, compare=False)  # for a dov: its values' one role, when known

    def __str__(self) -> str:
        return self.target


@dataclass(frozen=True)
class PathRef:
    """A builtin path such as `obs.image` or `ref.image.first` or a parameter."""

    text: str
    span: Span | None = field(default=None, compare=False)

    def __str__(self) -> str:
        return self.text


@dataclass(frozen=True)
class CallValue:
    fn: str
    role: str | None
    args: tuple[Any, ...] = ()
    kwargs: dict[str, Any] = field(default_factory=dict)
    span: Span | None = field(default=None, compare=False)

    def __str__(self) -> str:
        return f"{self.fn}(...)"


def with_article(noun: str) -> str:
    """`a robot`, `an element`."""
    return ("an " if noun[:1] in "aeiou" else "a ") + noun


def describe(v: Any) -> str:
    if isinstance(v, CallValue):
        return f"`{v.fn}(...)`, {with_article(v.role or 'call')}"
    if isinstance(v, DeclRef):
        if v.decl_kind == "unknown":
            return f"`{v.target}`, which names nothing in scope"
        if v.decl_kind == "dov" and v.values is not None:
            return f"`{v.target}`, a dov of {v.values} values"
        return f"`{v.target}`, {with_article(v.role or v.decl_kind)}"
    if isinstance(v, PathRef):
        return f"`{v.text}`"
    if isinstance(v, bool):
        return "`true`" if v else "`false`"
    if isinstance(v, (int, float)):
        return f"the number `{v}`"
    if isinstance(v, str):
        return f'the string "{v}"'
    if isinstance(v, tuple) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v):
        return "a range"
    if isinstance(v, list):
        return "a list"
    return type(v).__name__


def _decl(*kinds: str) -> Any:
    wanted = " or ".join(kinds)

    def check(v: Any) -> DeclRef:
        if isinstance(v, DeclRef) and (v.decl_kind in kinds or (v.role is not None and v.role in kinds)):
            return v
        raise ValueError(f"expected the name of {with_article(wanted)}, found {describe(v)}")

    return BeforeValidator(check)


def Decl(*kinds: str) -> Any:
    """A reference to a declaration of one of these kinds (or element roles)."""
    return Annotated[DeclRef, _decl(*kinds)]


def _role(*roles: str) -> Any:
    wanted = " or ".join(roles)

    def check(v: Any) -> CallValue:
        if isinstance(v, CallValue) and v.role in roles:
            return v
        raise ValueError(f"expected {with_article(wanted)}, found {describe(v)}")

    return BeforeValidator(check)


def Role(*roles: str) -> Any:
    """A call (or bare name) of a registered kind of one of these roles."""
    return Annotated[CallValue, _role(*roles)]


def _calls(*fns: str) -> Any:
    wanted = " or ".join(f"`{f}(...)`" for f in fns)

    def check(v: Any) -> CallValue:
        if isinstance(v, CallValue) and v.fn in fns:
            return v
        raise ValueError(f"expected {wanted}, found {describe(v)}")

    return BeforeValidator(check)


def Calls(*fns: str) -> Any:
    """A call of one of these kinds (e.g. the placements `uniform`, `fixed`, `drop`)."""
    return Annotated[CallValue, _calls(*fns)]


def _path(v: Any) -> PathRef | DeclRef:
    if isinstance(v, (PathRef, DeclRef)):
        return v
    raise ValueError(f"expected a name such as `obs.image`, found {describe(v)}")


Path = Annotated[Any, BeforeValidator(_path)]


def _vec(n: int) -> Any:
    def check(v: Any) -> tuple[float, ...]:
        if isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            return tuple(float(x) for x in v)
        raise ValueError(f"expected a list of {n} numbers, found {describe(v)}")

    return BeforeValidator(check)


Vec2 = Annotated[tuple[float, float], _vec(2)]
Vec3 = Annotated[tuple[float, float, float], _vec(3)]


def _color(v: Any) -> tuple[float, float, float, float]:
    if isinstance(v, CallValue) and v.fn in ("rgb", "rgba"):
        return v.kwargs["_color"]  # type: ignore[no-any-return]
    if isinstance(v, list) and len(v) in (3, 4) and all(isinstance(x, (int, float)) for x in v):
        vals = [float(x) for x in v] + ([1.0] if len(v) == 3 else [])
        return (vals[0], vals[1], vals[2], vals[3])
    raise ValueError(f"expected a colour such as `rgba(1, 0, 0, 1)`, found {describe(v)}")


Color = Annotated[tuple[float, float, float, float], BeforeValidator(_color)]


def _range(v: Any) -> tuple[float, float]:
    if isinstance(v, tuple) and len(v) == 2:
        return v  # type: ignore[return-value]
    if isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v):
        return (v[0], v[1])
    raise ValueError(f"expected a range such as `1..4` or `[lo, hi]`, found {describe(v)}")


def _ordered(v: tuple[float, float]) -> tuple[float, float]:
    if v[0] > v[1]:
        raise ValueError(f"expected a range whose low end is not above its high end, found {v[0]}..{v[1]}")
    return v


Interval = Annotated[tuple[float, float], BeforeValidator(_range), AfterValidator(_ordered)]


def _positive(v: float) -> float:
    if v <= 0:
        raise ValueError(f"expected a positive number, found {v}")
    return v


Positive = Annotated[float, AfterValidator(_positive)]
PositiveInt = Annotated[int, AfterValidator(_positive)]


def _probability(v: float) -> float:
    if not 0 <= v <= 1:
        raise ValueError(f"expected a number in [0, 1], found {v}")
    return v


Probability = Annotated[float, AfterValidator(_probability)]


def _whole(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v:
        raise ValueError(f"expected a whole number, found {describe(v)}")
    return int(v)


def int_range(v: Any) -> tuple[int, int]:
    lo, hi = _range(v)
    lo_i, hi_i = _whole(lo), _whole(hi)
    if lo_i > hi_i:
        raise ValueError(f"expected a range whose low end is not above its high end, found {lo_i}..{hi_i}")
    if lo_i < 0:
        raise ValueError(f"expected a range of non-negative whole numbers, found {lo_i}..{hi_i}")
    return (lo_i, hi_i)


IntRange = Annotated[tuple[int, int], BeforeValidator(int_range)]
"""An inclusive range of whole numbers, `1..6` (both ends included)."""


def _data_file(v: Any) -> str:
    """A file inside a simulator's data folder (e.g. pybullet_data), named
    relative to it; specs never name files outside the data folders."""
    if not isinstance(v, str):
        raise ValueError(f"expected a data file path such as \"kuka_iiwa/model.urdf\", found {describe(v)}")
    if not v or v.startswith(("/", "\\")) or (len(v) > 1 and v[1] == ":"):
        raise ValueError(f"expected a path relative to the data folder, found \"{v}\"")
    parts = v.replace("\\", "/").split("/")
    if any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"expected a path inside the data folder (no empty, `.` or `..` parts), found \"{v}\"")
    return v


DataFile = Annotated[str, BeforeValidator(_data_file)]


def _expression(v: Any) -> Any:
    """Operands of embedding arithmetic: a path (`obs.scene`), an embedding
    or skill call, a declared value, or a number."""
    if isinstance(v, (PathRef, DeclRef, CallValue)) or (isinstance(v, (int, float)) and not isinstance(v, bool)):
        return v
    raise ValueError(f"expected an expression such as `phi_o(obs.outcome)`, found {describe(v)}")


Expr = Annotated[Any, BeforeValidator(_expression)]


def _thing(v: Any) -> DeclRef | PathRef:
    """An object named by a declared element, a DoV whose values are
    elements (the world's value), or a skill parameter."""
    if isinstance(v, DeclRef) and (v.decl_kind == "element" or v.role == "element"):
        return v
    if isinstance(v, DeclRef) and v.decl_kind == "dov" and v.values in (None, "element"):
        return v  # the world's value of a dov of elements (None: its values' roles differ or are not known)
    if isinstance(v, PathRef) and v.text.isidentifier() and v.text not in _DATA_ROOTS:
        return v  # a skill parameter, bound when the skill is applied
    raise ValueError(f"expected the name of an element (or a skill parameter), found {describe(v)}")


_DATA_ROOTS = ("obs", "ref", "demo", "episode")


Thing = Annotated[Any, BeforeValidator(_thing)]
