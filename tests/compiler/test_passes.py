"""The compiler passes: order, invariants after each, dumps, and the world
questions answered without enumerating worlds."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import pytest
from compiler_helpers import SHIPPED, SPECS

import compodsl
from compodsl import passes
from compodsl.passes.invariants import check_invariants
from compodsl.passes.state import Compilation
from compodsl.synthetic import universe_text
from compodsl.worlds import World, WorldSpace


def rel(path: object) -> str:
    return str(path).split("/work/main/")[-1] if "/work/main/" in str(path) else str(path)


@pytest.mark.parametrize("path", SHIPPED + [SPECS / "base.compo", SPECS / "arithmetic.compo"], ids=rel)
def test_every_pass_keeps_the_invariants(path: object) -> None:
    spec = compodsl.load(str(path))
    c = passes.run(spec, check=True)
    assert c.shapes is not None and c.types is not None
    for name in passes.NAMES:
        assert passes.dump_of(name)(c).strip()


def test_passes_are_listed_once_in_order_and_run_alone() -> None:
    assert passes.NAMES == ("enumerate_worlds", "resolve_splits", "check_coverage", "build_dags",
                            "infer_shapes", "type_arithmetic")
    c = Compilation(compodsl.load(str(SPECS / "base.compo")))
    for name, fn, _ in passes.PASSES:
        before = c
        c = fn(c)
        assert before.worlds is None or before.worlds is c.worlds  # a pass never rewrites what an earlier one set
        check_invariants(c, name)


def test_run_stops_after_a_pass() -> None:
    c = passes.run(compodsl.load(str(SPECS / "base.compo")), until="check_coverage")
    assert c.coverage is not None and c.graph is None


def test_split_plan_agrees_with_world_space() -> None:
    text = (SPECS / "base.compo").read_text()
    for clause in ["holdout arm3/green", "holdout */green, arm2/red", "train arm2/*, arm3/red",
                   'split = hold_out_value(dov = task, value = "green", keep = 1)',
                   'holdout arm2/blue\n  split = hold_out_value(dov = robot, value = "arm3", keep = 2)']:
        spec = compodsl.parse(text.replace("holdout arm3/green", clause), "x.compo")
        c = passes.run(spec, until="resolve_splits", check=True)  # the invariant compares every world
        plan = c.need_splits()
        space = c.need_worlds().space
        for w in space:
            assert plan.split(w) == space.split(w), (clause, w.name)


def test_coverage_counts_training_worlds_per_module() -> None:
    c = passes.run(compodsl.load("specs/modular/reach_colors.compo"))
    assert c.coverage is not None
    assert c.coverage.trained[("task", "black")] == 2  # arm3/black, arm3s/black; arm4/black is held out
    assert c.coverage.trained[("robot", "arm4")] == 3
    assert c.coverage.module_count == 7


def test_shapes_follow_the_scene_and_robot_kinds() -> None:
    c = passes.run(compodsl.load("specs/modular/reach_colors.compo"))
    t = c.need_shapes()
    assert t.fields["image"].fact.shapes == ((64, 80, 3),)  # camera height x width x 3
    assert t.fields["ee"].fact.shapes == ((3,),)
    assert t.fields["qpos"].fact.dov == "robot" and t.fields["qpos"].fact.shapes == ((3,), (3,), (4,))
    robot = t.families["robot"]
    assert robot.member("arm4").out == (4,) and robot.member("arm3").out == (3,)
    assert robot.member("arm4").inputs == ((12,), (8,))  # bottleneck 12; 4 joint positions + 4 velocities
    assert t.families["task"].out.shapes == ((12,),)


def test_world_graph_uses_the_world_members() -> None:
    c = passes.run(compodsl.load("specs/modular/reach_colors.compo"))
    g = c.need_graph().world_graph(World(("robot", "task"), ("arm4", "black")))
    assert set(g.nodes) == {"task[black]", "robot[arm4]"}
    assert list(g.edges) == [("task[black]", "robot[arm4]")]


def test_a_billion_worlds_are_never_materialised(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(self: WorldSpace) -> Iterator[World]:
        raise AssertionError("a pass iterated every world of the universe")

    spec = compodsl.parse(universe_text(1000), "big.compo")
    monkeypatch.setattr(WorldSpace, "__iter__", refuse)
    c = passes.run(spec, check=True)
    w = c.need_worlds()
    assert w.size == 10**9
    plan = c.need_splits()
    assert plan.count("holdout") == 1000 + 1000 + 1000  # three disjoint boxes
    assert plan.split(w.space.at(123_456_789)) == "train"
    assert plan.split(w.space.world("r1/t2/o9")) == "holdout"
    assert plan.split(w.space.world("r1/t5/o9")) == "train"
    assert c.need_shapes().families["robot"].member("r3").out == (5,)


def test_count_union_against_enumeration() -> None:
    from compodsl.passes.resolve_splits import count_union

    sizes = (3, 4, 2)
    boxes = [(0, None, None), (None, 1, 1), (2, 3, None), (None, None, 0)]
    for k in range(len(boxes) + 1):
        for chosen in itertools.combinations(boxes, k):
            pts = {p for p in itertools.product(*map(range, sizes))
                   if any(all(b is None or b == x for b, x in zip(box, p, strict=True)) for box in chosen)}
            assert count_union(list(chosen), sizes) == len(pts)


def test_a_robot_dov_may_declare_its_robots_in_place() -> None:
    """`dov robot { arm2 = planar_arm(...) }` is the same universe as naming robot declarations."""
    path = Path(__file__).resolve().parents[1] / "runtime" / "tiny_reach.compo"
    text = path.read_text()
    inline = text.replace("dov robot { arm2 arm3 }", "dov robot {\n"
                          "  arm2 = planar_arm(links = [0.5, 0.5], torque_limit = 2.0)\n"
                          "  arm3 = planar_arm(links = [0.4, 0.4, 0.4], torque_limit = 2.0)\n}")
    assert inline != text
    named, placed = (passes.run(compodsl.parse(t, str(path))) for t in (text, inline))
    assert placed.need_worlds().robot_dov is not None
    a, b = named.need_shapes(), placed.need_shapes()
    assert a.robots == b.robots and list(b.robots) == ["arm2", "arm3"]
    assert {n: f.fact for n, f in a.fields.items()} == {n: f.fact for n, f in b.fields.items()}
    assert b.families["robot"].member("arm3").out == (3,)


def test_spec_lookups_read_an_index_built_once_per_decls(monkeypatch: pytest.MonkeyPatch) -> None:
    """`Spec.local` scans the declarations once, not per lookup (a scan per lookup made
    shape inference over a 1,000-value universe quadratic: bench/compile_scale.py); the
    first declaration of a name wins, as the scan's did, and a `model_copy` with new
    declarations gets a fresh index."""
    spec = compodsl.parse(universe_text(10), "u.compo")
    scans = 0
    named = compodsl.ir.Spec.named

    def counting(self: compodsl.ir.Spec) -> Iterator[compodsl.ir.NamedDecl]:
        nonlocal scans
        scans += 1
        return named(self)

    monkeypatch.setattr(compodsl.ir.Spec, "named", counting)
    decls = list(named(spec))
    assert all(spec.local(d.name) is next(e for e in decls if e.name == d.name) for d in decls)
    assert spec.local("no_such_name") is None
    assert scans == 1
    first = decls[0]
    copy = spec.model_copy(update={"decls": (first.model_copy(update={"name": "renamed"}), *spec.decls)})
    assert copy.local("renamed") is not None and spec.local("renamed") is None
    assert scans == 2
