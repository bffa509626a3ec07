"""Registry of kinds: every callable word a spec may use, with its schema.

One decorator registers a kind (a robot like `planar_arm`, a scene element like
`block`, a task like `reach`, an expert, a loss, a layer...) together with the
pydantic model of its parameters. The resolver checks every call in a spec
against these schemas, so an unknown, missing or mistyped parameter is a
diagnostic at the parameter's span. Backends and the runtime attach their
implementations to the same names.

Kind names are unique across roles, so `reach(...)` means one thing everywhere.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict

ROLES = (
    "robot", "element", "camera",  # scene elements (`robot X = ...`, `element`, `camera`)
    "task",  # DoV values that say what a world asks for
    "value",  # pure values: colours, placements, ranges
    "observation", "cost",  # observation sources and cost terms
    "split",  # universe split rules
    "expert", "method", "optimizer", "metric", "baseline", "case",  # train / evaluate
    "loss", "predicate", "proposals", "featurizer", "init", "layer",  # learning parts
    "settings",  # block schemas (universe, train, ...), not callable
)


class Params(BaseModel):
    """Base of every parameter schema: strict names, frozen values."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    def no_effect(self) -> dict[str, str]:
        """Parameters these values make meaningless, each with why: given in a spec, each is
        a warning (W209), since a value the lowering ignores silently misleads its reader."""
        return {}


P = TypeVar("P", bound=type[Params])


@dataclass(frozen=True)
class Kind:
    name: str
    role: str
    schema: type[Params]
    positional: tuple[str, ...] = ()
    doc: str = ""
    # Implementations attached by backends or the runtime, keyed by who provides them.
    impls: dict[str, Any] = field(default_factory=dict, compare=False)


_KINDS: dict[str, Kind] = {}


def register(role: str, name: str, *, positional: Iterable[str] = ()) -> Callable[[P], P]:
    """Class decorator: register `name` as a kind of `role` with this schema."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}")

    def wrap(schema: P) -> P:
        if name in _KINDS and _KINDS[name].schema is not schema:
            raise ValueError(f"kind {name!r} is already registered as a {_KINDS[name].role}")
        _KINDS[name] = Kind(name, role, schema, tuple(positional), (schema.__doc__ or "").strip())
        return schema

    return wrap


def get(name: str) -> Kind | None:
    _ensure_loaded()
    return _KINDS.get(name)


def kinds(*roles: str) -> list[Kind]:
    _ensure_loaded()
    return [k for k in _KINDS.values() if not roles or k.role in roles]


def names(*roles: str) -> list[str]:
    return [k.name for k in kinds(*roles)]


_loaded = False


def _ensure_loaded() -> None:
    """Import the built-in vocabulary once (it registers itself)."""
    global _loaded
    if not _loaded:
        _loaded = True
        import compodsl.vocabulary  # noqa: F401
