"""Pass 1, world enumeration: choose the universe and index its worlds lazily.

Takes the loaded IR, returns a `WorldTable`: the universe's DoVs with their
values and a `WorldSpace` that enumerates worlds on demand. Nothing here is
proportional to the number of worlds (a 10^9-world universe costs its DoV
values, not its product).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from compodsl import ir, registry
from compodsl.errors import CompileError, Diagnostic
from compodsl.evaluate import owner_of, setting
from compodsl.passes.state import Compilation, find
from compodsl.worlds import World, WorldSpace, universes


@dataclass(frozen=True)
class DovInfo:
    name: str
    decl: ir.Dov
    values: tuple[str, ...]
    # The robot each value names (or declares in place), when this DoV varies the robot.
    robots: tuple[str, ...] | None
    # The spec that declares the DoV: where a value declared in place resolves its names.
    home: ir.Spec = field(repr=False, compare=False)


@dataclass(frozen=True)
class WorldTable:
    universe: ir.Universe
    space: WorldSpace
    dovs: tuple[DovInfo, ...]

    @property
    def size(self) -> int:
        return len(self.space)

    def dov(self, name: str) -> DovInfo | None:
        for d in self.dovs:
            if d.name == name:
                return d
        return None

    @property
    def robot_dov(self) -> DovInfo | None:
        for d in self.dovs:
            if d.robots is not None:
                return d
        return None

    def first_with(self, dov: str, value: str) -> World:
        """The first world (in enumeration order) with `dov = value`."""
        vals = tuple(value if d.name == dov else d.values[0] for d in self.dovs)
        return World(self.space.dovs, vals)


def choose_universe(spec: ir.Spec, name: str | None) -> ir.Universe:
    found = universes(spec)
    if name is not None:
        for u in found:
            if u.name == name:
                return u
        raise CompileError(Diagnostic("E301", f"spec has no universe `{name}`", None,
                                      "its universes: " + (", ".join(u.name for u in found) or "none")))
    for t in spec.of_kind(ir.Train):
        s = setting(t.settings, "universe")
        if isinstance(s and s.value, ir.Ref):
            assert s is not None and isinstance(s.value, ir.Ref)
            return choose_universe(spec, s.value.target)
    if not found:
        raise CompileError(Diagnostic("E302", "spec declares no universe", None,
                                      "declare one: `universe u = robot * task { ... }`"))
    if len(found) > 1:
        raise CompileError(Diagnostic("E303", f"spec declares {len(found)} universes and does not say which to "
                                      "train", found[1].span,
                                      "name one with `train { universe = " + found[0].name + " }`"))
    return found[0]


def _robots(spec: ir.Spec, dov: ir.Dov) -> tuple[str, ...] | None:
    """The robots a DoV varies, if every value is one: a robot declaration by name
    (`arms.arm3`) or a robot kind's call in place (`arm3 = planar_arm(...)`)."""
    names = []
    for v in dov.values:
        if isinstance(v.value, ir.Call):
            kind = registry.get(v.value.fn)
            if kind is None or kind.role != "robot":
                return None
            names.append(v.name)
            continue
        d = find(spec, v.value.target) if isinstance(v.value, ir.Ref) else None
        if not (isinstance(d, ir.Element) and d.role == "robot"):
            return None
        names.append(v.value.target)  # type: ignore[union-attr]
    return tuple(names)


def enumerate_worlds(c: Compilation) -> Compilation:
    universe = choose_universe(c.spec, c.universe_name)
    space = WorldSpace(c.spec, universe)
    dovs = tuple(DovInfo(d.name, d, vals, _robots(c.spec, d), owner_of(c.spec, ref.target))
                 for ref, d, vals in zip(universe.dovs, space.dov_decls, space.values, strict=True))
    robot_dovs = [d for d in dovs if d.robots is not None]
    if len(robot_dovs) > 1:
        raise CompileError(Diagnostic("E304", f"dovs `{robot_dovs[0].name}` and `{robot_dovs[1].name}` both vary "
                                      "the robot; a world has one robot", robot_dovs[1].decl.span,
                                      "merge them into one dov of robots"))
    return c.with_(universe_name=universe.name, worlds=WorldTable(universe, space, dovs))


def dump(c: Compilation) -> str:
    w = c.need_worlds()
    lines = [f"universe {w.universe.name}: {w.size} world(s)"]
    for d in w.dovs:
        tag = " (robots)" if d.robots is not None else ""
        lines.append(f"  dov {d.name}{tag}: {len(d.values)} value(s): " + _clip(d.values))
    return "\n".join(lines)


def _clip(names: tuple[str, ...], n: int = 12) -> str:
    return ", ".join(names[:n]) + (f", ... ({len(names) - n} more)" if len(names) > n else "")
