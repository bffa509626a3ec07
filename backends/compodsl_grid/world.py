"""Scene lowering for the grid backend: a spec's crafting world -> lookup tables.

Takes a loaded `ir.Spec`, finds its crafting scene (the universe's `scene`, or
the one scene holding a `grid_world`), and compiles the declared object kinds,
agent and rules into a `GridModel`: flat numpy tables indexed by kind number
(0 = empty cell / empty hand) that the vectorised and the single-env steppers
both read. Nothing about trees or axes is known here; it all comes from the
spec, and a mistake in it is a `GridError` at the spec line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from compodsl import ir
from compodsl.errors import CompoError, Diagnostic, did_you_mean
from compodsl.evaluate import owner_of, params, settings_model
from compodsl.spans import Span
from compodsl.vocabulary.grid import GridAgent, GridObject, GridWorld, RuleSettings
from compodsl.vocabulary.types import DeclRef

ACTIONS = ("up", "down", "left", "right", "pickup", "drop")
UP, DOWN, LEFT, RIGHT, PICKUP, DROP = range(6)
# Row/column offsets of the four moves, indexed by action.
MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0], [0, 0]], dtype=np.int16)
NO_RULE = -1  # `result` entry where no rule fires
REMOVED = 0  # `result` entry of a rule that removes the entered object


class GridError(CompoError):
    stage = "grid backend"


@dataclass(frozen=True)
class Rule:
    """One compiled transition (kind numbers; `becomes` 0 means removed)."""

    name: str
    enter: int
    holding: int | None
    becomes: int
    hunger: float | None
    span: Span | None = None


@dataclass(frozen=True)
class GridModel:
    """A compiled crafting world. Kinds are numbered 1..K in scene order."""

    rows: int
    cols: int
    cell: int
    objects: tuple[int, int]  # objects per reset, inclusive
    hunger0: float
    reachable: bool
    kinds: tuple[str, ...]  # kinds[k - 1] is the name of kind k
    blocking: npt.NDArray[np.bool_]  # [K + 1]
    pickable: npt.NDArray[np.bool_]  # [K + 1]
    weight: npt.NDArray[np.float64]  # [K + 1], sums to 1 over the kinds with weight
    min_count: npt.NDArray[np.int64]  # [K + 1]
    # result[e, h]: what the entered kind e becomes when the agent holds h
    # (NO_RULE, REMOVED or a kind); rule_id[e, h]: which rule (or -1).
    result: npt.NDArray[np.int16]
    rule_id: npt.NDArray[np.int16]
    hunger_set: npt.NDArray[np.float32]  # [K + 1, K + 1], NaN where hunger is untouched
    rules: tuple[Rule, ...]
    sprites: npt.NDArray[np.float32]  # [K + 2, cell, cell, 3]; K + 1 is the agent
    sprites_u8: npt.NDArray[np.uint8]  # the same, as finished pixels (one sprite per cell)
    spans: dict[str, Span] = field(default_factory=dict, compare=False)

    @property
    def n_kinds(self) -> int:
        return len(self.kinds)

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return ((self.rows + 1) * self.cell, self.cols * self.cell, 3)

    def kind(self, name: str) -> int:
        """The number of a kind by name (1-based)."""
        try:
            return self.kinds.index(name) + 1
        except ValueError:
            raise GridError(Diagnostic("E632", f"the crafting world has no object kind `{name}`", None,
                                       did_you_mean(name, self.kinds))) from None

    def blocks(self, entered: int, held: int) -> bool:
        """Whether entering a cell of kind `entered` while holding `held` stops the agent."""
        r = int(self.result[entered, held])
        after = entered if r == NO_RULE else r
        return bool(self.blocking[after])


# ---- finding the world in the spec --------------------------------------------
@dataclass(frozen=True)
class _Found:
    decl: ir.Element
    owner: ir.Spec  # the file that declares it


def _lookup(spec: ir.Spec, target: str) -> _Found | None:
    d = spec.lookup(target)
    if isinstance(d, ir.Element):
        return _Found(d, owner_of(spec, target))
    return None


def find_scene(spec: ir.Spec) -> tuple[ir.Scene, ir.Spec]:
    """The crafting scene: the first universe's `scene`, else the one scene with a grid_world."""
    for u in spec.of_kind(ir.Universe):
        for s in u.settings:
            if s.name == "scene" and isinstance(s.value, ir.Ref):
                scene = spec.lookup(s.value.target)
                if isinstance(scene, ir.Scene):
                    return scene, owner_of(spec, s.value.target)
    candidates: list[tuple[ir.Scene, ir.Spec]] = []
    for owner in [spec, *spec.library.values()]:
        for scene in owner.of_kind(ir.Scene):
            for m in scene.members:
                f = _lookup(owner, m.target)
                if f is not None and f.decl.value.fn == "grid_world":
                    candidates.append((scene, owner))
                    break
    if not candidates:
        raise GridError(Diagnostic("E633", "no crafting world: no scene has a `grid_world` member", spec.span,
                                   "declare `element world = grid_world(...)` and list it in a `scene`"))
    if len(candidates) > 1:
        names = ", ".join(f"`{sc.name}`" for sc, _ in candidates)
        raise GridError(Diagnostic("E634", f"several scenes hold a grid world ({names})", candidates[1][0].span,
                                   "declare a universe whose `scene` names the one to run"))
    return candidates[0]


def compile_world(spec: ir.Spec) -> GridModel:
    """Compile the spec's crafting scene into a `GridModel`."""
    scene, owner = find_scene(spec)
    world: tuple[GridWorld, _Found] | None = None
    agent: tuple[GridAgent, _Found] | None = None
    objects: list[tuple[str, GridObject, _Found]] = []
    diags: list[Diagnostic] = []
    for m in scene.members:
        f = _lookup(owner, m.target)
        if f is None:
            continue
        p = params(f.decl.value, f.owner)
        if isinstance(p, GridWorld):
            if world is not None:
                diags.append(Diagnostic("E634", f"scene `{scene.name}` has two grid worlds", m.span,
                                        "keep one `grid_world` per scene"))
            world = (p, f)
        elif isinstance(p, GridAgent):
            if agent is not None:
                diags.append(Diagnostic("E634", f"scene `{scene.name}` has two agents", m.span,
                                        "keep one `grid_agent` per scene"))
            agent = (p, f)
        elif isinstance(p, GridObject):
            objects.append((f.decl.name, p, f))
        else:
            diags.append(Diagnostic("E635", f"`{m.text}` is a `{f.decl.value.fn}`, which the grid backend "
                                    "cannot place", m.span, "crafting scenes hold grid_world, grid_agent and "
                                    "grid_object elements"))
    if world is None:
        diags.append(Diagnostic("E633", f"scene `{scene.name}` has no `grid_world` member", scene.span,
                                "add the grid: `element world = grid_world(...)`"))
    if agent is None:
        diags.append(Diagnostic("E633", f"scene `{scene.name}` has no `grid_agent` member", scene.span,
                                "add the agent: `element agent = grid_agent(color = ...)`"))
    if not objects:
        diags.append(Diagnostic("E633", f"scene `{scene.name}` has no `grid_object` members", scene.span,
                                "declare object kinds with `grid_object(...)` and list them in the scene"))
    names = [n for n, _, _ in objects]
    for i, n in enumerate(names):
        if n in names[:i]:
            diags.append(Diagnostic("E605", f"two object kinds are named `{n}`", objects[i][2].decl.span,
                                    "object kinds are told apart by name; rename one"))
    if diags:
        raise GridError(diags)
    assert world is not None and agent is not None
    wp, wf = world
    if wp.cell % 3:
        raise GridError(Diagnostic("E606", f"cell size {wp.cell} is not a multiple of 3", wf.decl.span,
                                   "sprites are 3x3 patterns scaled up; use cell = 3, 6, 9, ..."))
    lo, hi = int(wp.objects[0]), int(wp.objects[1])
    need = sum(o.min_count for _, o, _ in objects)
    if hi + 1 > wp.rows * wp.cols:
        raise GridError(Diagnostic("E607", f"{hi} objects and the agent do not fit in a {wp.rows}x{wp.cols} grid",
                                   wf.decl.span, "lower `objects` or enlarge the grid"))
    if need > hi:
        raise GridError(Diagnostic("E607", f"the object kinds' `min_count`s add to {need}, above the {hi} "
                                   "objects a reset places", wf.decl.span, "raise `objects` or lower a min_count"))
    if lo > need and sum(o.weight for _, o, _ in objects) == 0:
        raise GridError(Diagnostic("E607", "no object kind has a `weight`, so a reset cannot draw objects beyond "
                                   "the minimums", wf.decl.span, "give some kinds `weight = ...`"))
    key_of = {(f.owner.file, f.decl.name): i + 1 for i, (_, _, f) in enumerate(objects)}
    K = len(objects)
    blocking = np.zeros(K + 1, bool)
    pickable = np.zeros(K + 1, bool)
    weight = np.zeros(K + 1)
    min_count = np.zeros(K + 1, np.int64)
    for k, (_, o, _) in enumerate(objects, start=1):
        blocking[k], pickable[k], weight[k], min_count[k] = o.blocking, o.pickable, o.weight, o.min_count
    if weight.sum() > 0:
        weight /= weight.sum()
    rules = _compile_rules(wp, wf, key_of)
    result = np.full((K + 1, K + 1), NO_RULE, np.int16)
    rule_id = np.full((K + 1, K + 1), -1, np.int16)
    hunger_set = np.full((K + 1, K + 1), np.nan, np.float32)
    # Rules that name a held tool take precedence over rules for any hand.
    order = sorted(range(len(rules)), key=lambda i: rules[i].holding is None)
    for i in order:
        r = rules[i]
        for h in ([r.holding] if r.holding is not None else range(K + 1)):
            if rule_id[r.enter, h] >= 0:
                other = rules[rule_id[r.enter, h]]
                if (other.holding is None) == (r.holding is None):
                    raise GridError(Diagnostic("E608", f"rules `{other.name}` and `{r.name}` both fire on "
                                               f"entering `{objects[r.enter - 1][0]}`", r.span,
                                               "give them different `enter` or `holding` objects"))
                continue
            result[r.enter, h] = r.becomes if r.becomes else REMOVED
            rule_id[r.enter, h] = i
            if r.hunger is not None:
                hunger_set[r.enter, h] = r.hunger
    sprites = _sprites(wp.cell, [o for _, o, _ in objects], agent[0])
    spans = {n: f.decl.span for n, _, f in objects if f.decl.span is not None}
    return GridModel(
        rows=wp.rows, cols=wp.cols, cell=wp.cell, objects=(lo, hi), hunger0=wp.hunger, reachable=wp.reachable,
        kinds=tuple(names), blocking=blocking, pickable=pickable, weight=weight, min_count=min_count,
        result=result, rule_id=rule_id, hunger_set=hunger_set, rules=tuple(rules), sprites=sprites,
        sprites_u8=(np.clip(sprites, 0.0, 1.0) * 255).astype(np.uint8), spans=spans,
    )


def _compile_rules(wp: GridWorld, wf: _Found, key_of: dict[tuple[str, str], int]) -> list[Rule]:
    rules: list[Rule] = []
    diags: list[Diagnostic] = []
    for ref in wp.rules:
        decl = wf.owner.lookup(ref.target)
        if not isinstance(decl, ir.Rule):
            continue
        owner = owner_of(wf.owner, ref.target)
        rs = settings_model("rule", decl.settings, owner)
        assert isinstance(rs, RuleSettings)

        def kind_of(r: DeclRef | None, setting: str, rule: ir.Rule = decl, owner: ir.Spec = owner) -> int | None:
            if r is None:
                return None
            f = _lookup(owner, r.target)
            key = (f.owner.file, f.decl.name) if f is not None else None
            if key is None or key not in key_of:
                span = next((s.span for s in rule.settings if s.name == setting), rule.span)
                diags.append(Diagnostic("E609", f"rule `{rule.name}`: `{r.target}` is not an object kind of this "
                                        "crafting scene", span, "list it in the scene, or name one of: "
                                        + ", ".join(n for _, n in key_of)))
                return None
            return key_of[key]

        enter = kind_of(rs.enter, "enter")
        holding = kind_of(rs.holding, "holding")
        becomes = kind_of(rs.becomes, "becomes")
        if enter is None or (rs.holding is not None and holding is None) or (rs.becomes is not None and becomes is None):
            continue
        if not rs.removes and becomes is None:
            becomes = enter  # a rule that only changes hunger leaves the object in place
        rules.append(Rule(decl.name, enter, holding, 0 if rs.removes else int(becomes or 0), rs.hunger, decl.span))
    if diags:
        raise GridError(diags)
    return rules


def _sprites(cell: int, objects: list[GridObject], agent: GridAgent) -> npt.NDArray[np.float32]:
    """The authors' sprites: an occupied cell is 0.1 grey with one pixel of the
    kind's colour (which pixel, per kind, tells overlapping kinds apart)."""
    out = np.zeros((len(objects) + 2, 3, 3, 3), np.float32)
    for k, (color, pixel) in enumerate([(o.color, o.pixel) for o in objects] + [(agent.color, agent.pixel)], 1):
        out[k] = 0.1
        out[k, pixel // 3, pixel % 3] = color[:3]
    scale = cell // 3
    return np.repeat(np.repeat(out, scale, axis=1), scale, axis=2)


def describe(model: GridModel) -> dict[str, Any]:
    """A JSON-able summary (for reports and the dataset manifest)."""
    return {
        "grid": [model.rows, model.cols], "cell": model.cell, "objects": list(model.objects),
        "kinds": {n: {"blocking": bool(model.blocking[k]), "pickable": bool(model.pickable[k])}
                  for k, n in enumerate(model.kinds, 1)},
        "rules": [r.name for r in model.rules],
    }
