"""The shipped thesis programs load, and state what the thesis states.

Each test reads one program through the public API (`compodsl.load`, the IR,
`WorldSpace`, `evaluate.params`) and checks the structure a reproduction
relies on: worlds and splits, module families and their DoV index, the
figures of REFERENCE.md (batch sizes, λ, entropy weights, object counts).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import pytest

import compodsl
from compodsl import ir
from compodsl.errors import CompoWarning
from compodsl.evaluate import params, py_value, setting, settings_model
from compodsl.worlds import WorldSpace, universes

ROOT = Path(__file__).resolve().parents[2]
SPECS = ROOT / "specs"
SHIPPED = sorted(p.relative_to(ROOT).as_posix() for p in SPECS.rglob("*.compo"))


def load(rel: str) -> ir.Spec:
    return compodsl.load(ROOT / rel)


def space(spec: ir.Spec, name: str | None = None) -> WorldSpace:
    us = universes(spec)
    u = next(u for u in us if name is None or u.name == name)
    return WorldSpace(spec, u)


def split_names(ws: WorldSpace, split: str) -> list[str]:
    return [w.name for w in ws.iter_split(split)]  # type: ignore[arg-type]


def block(spec: ir.Spec, cls: type[Any], name: str | None) -> Any:
    return next(d for d in spec.of_kind(cls) if d.name == name)


def dov_values(spec: ir.Spec, name: str) -> dict[str, ir.Value]:
    d = spec.lookup(name)
    assert isinstance(d, ir.Dov)
    return {v.name: v.value for v in d.values}


def call_of(spec: ir.Spec, value: ir.Value) -> ir.Call:
    """The kind call a DoV value stands for (following references)."""
    if isinstance(value, ir.Ref):
        d = spec.lookup(value.target)
        assert isinstance(d, ir.Element), value.target
        return d.value
    assert isinstance(value, ir.Call)
    return value


def element_params(spec: ir.Spec, path: str) -> Any:
    d = spec.lookup(path)
    assert isinstance(d, ir.Element), path
    owner = spec
    for part in path.split(".")[:-1]:
        owner = owner.library[part]
    return params(d.value, owner)


def module(spec: ir.Spec, name: str) -> ir.Module:
    return next(m for m in spec.of_kind(ir.Module) if m.name == name)


@pytest.mark.parametrize("rel", SHIPPED)
def test_every_shipped_spec_loads_without_warnings(rel: str) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        spec = load(rel)
    assert spec.version == 1
    assert spec.decls
    # a shipped spec says nothing the lowering ignores (W209): it is what users copy from
    assert [str(w.message) for w in caught if issubclass(w.category, CompoWarning)] == []


def test_every_thesis_program_is_shipped() -> None:
    wanted = {
        "specs/modular/reach_colors.compo", "specs/modular/reach_positions.compo",
        "specs/modular/manipulation.compo", "specs/modular/visual_manipulation.compo",
        "specs/attention/pour.compo", "specs/attention/sweep.compo",
        "specs/grasp2vec/bin.compo", "specs/cpv/pick_place.compo",
    }
    assert wanted <= set(SHIPPED)


# ---- Chapter 3 ---------------------------------------------------------------------
def test_reach_colors_grid_and_families() -> None:
    spec = load("specs/modular/reach_colors.compo")
    ws = space(spec)
    assert len(ws) == 12
    assert split_names(ws, "holdout") == ["arm4/black"]
    assert len(split_names(ws, "train")) == 11
    assert ws.dovs == ("robot", "task")
    assert ws.values == (("arm3", "arm3s", "arm4"), ("red", "green", "yellow", "black"))
    task, robot = module(spec, "task"), module(spec, "robot")
    assert task.dov is not None and task.dov.target == "task" and task.output == "z"
    assert robot.dov is not None and robot.dov.target == "robot" and robot.output == "action"
    assert [i.text for i in task.inputs] == ["obs.image", "obs.ee"]
    assert [list(element_params(spec, f"arms.{a}").links) for a in ("arm3", "arm3s", "arm4")] == [
        [0.4, 0.4, 0.4], [0.2, 0.6, 0.4], [0.3, 0.3, 0.3, 0.3]]
    cam = element_params(spec, "top")
    assert (cam.width, cam.height) == (80, 64)
    black = element_params(spec, "black_block")
    assert black.size == 0.2 and black.color == (0.0, 0.0, 0.0, 1.0)
    train = settings_model("train", spec.of_kind(ir.Train)[0].settings, spec)
    assert train.batch == 25
    assert params(setting(spec.of_kind(ir.Train)[0].settings, "optimizer").value, spec).weight_decay == 0.005  # type: ignore[union-attr]
    evaluate = settings_model("evaluate", spec.of_kind(ir.Evaluate)[0].settings, spec)
    assert [b.fn for b in evaluate.baselines] == ["random", "wrong"]  # type: ignore[attr-defined]
    assert str(evaluate.baselines[1].args[0]) == "task.red"  # type: ignore[attr-defined]


def test_reach_positions_is_the_same_universe_on_positions() -> None:
    colors, positions = load("specs/modular/reach_colors.compo"), load("specs/modular/reach_positions.compo")
    a, b = space(colors), space(positions)
    assert [(w.name, a.split(w)) for w in a] == [(w.name, b.split(w)) for w in b]
    obs = positions.lookup("positions")
    assert isinstance(obs, ir.Observation)
    (field,) = obs.fields
    assert field.side == "extrinsic" and isinstance(field.value, ir.Call)
    assert field.value.fn == "object_positions"
    assert len(params(field.value, positions).elements) == 4  # type: ignore[attr-defined]
    assert [i.text for i in module(positions, "task").inputs] == ["obs.blocks", "obs.ee"]


def test_manipulation_grid_holdout_and_fig_3_7_runs() -> None:
    spec = load("specs/modular/manipulation.compo")
    ws = space(spec)
    assert len(ws) == 9
    assert split_names(ws, "holdout") == ["arm3/horizontal"]
    assert [len(element_params(spec, f"arms.{a}").links) for a in ("arm3", "arm4", "arm5")] == [3, 4, 5]
    tasks = {k: call_of(spec, v) for k, v in dov_values(spec, "task").items()}
    assert {k: c.fn for k, c in tasks.items()} == {"horizontal": "slide", "vertical": "slide", "block": "push"}
    drawers = {k: params(c, spec) for k, c in tasks.items() if c.fn == "slide"}
    assert element_params(spec, str(drawers["horizontal"].drawer)).slide == "horizontal"  # type: ignore[attr-defined]
    assert element_params(spec, str(drawers["vertical"].drawer)).slide == "vertical"  # type: ignore[attr-defined]
    cost = spec.lookup("manipulate")
    assert isinstance(cost, ir.Cost)
    assert any(isinstance(t.value, ir.Call) and t.value.fn == "shaping" for t in cost.terms)
    runs = {}
    for t in spec.of_kind(ir.Train):
        method = setting(t.settings, "method")
        if method is not None and isinstance(method.value, ir.Call) and method.value.fn == "ppo":
            p = params(method.value, spec)
            runs[t.name] = (p.init.fn, p.shaping)  # type: ignore[attr-defined]
            assert settings_model("train", t.settings, spec).worlds == ["arm3/horizontal"]  # type: ignore[attr-defined]
    assert runs == {"composed_init": ("composed", False), "wrong_task_init": ("wrong", False),
                    "scratch_shaped": ("scratch", True), "scratch_unshaped": ("scratch", False)}


def test_visual_manipulation_tasks_bring_their_scenes() -> None:
    spec = load("specs/modular/visual_manipulation.compo")
    ws = space(spec)
    assert len(ws) == 9
    assert split_names(ws, "holdout") == ["arm4/push"]
    tasks = {k: call_of(spec, v) for k, v in dov_values(spec, "task").items()}
    assert {k: c.fn for k, c in tasks.items()} == {"reach": "reach", "push": "push", "peg": "insert"}
    scenes = {str(params(c, spec).scene) for c in tasks.values()}  # type: ignore[attr-defined]
    assert scenes == {"reach_scene", "push_scene", "peg_scene"}
    hole = element_params(spec, "marked_hole")
    assert hole.marker_color == (0.0, 0.0, 0.0, 1.0)
    evaluate = settings_model("evaluate", spec.of_kind(ir.Evaluate)[0].settings, spec)
    assert evaluate.metric.fn == "object_distance"  # type: ignore[attr-defined]
    assert str(evaluate.baselines[1].args[0]) == "task.reach"  # type: ignore[attr-defined]


# ---- Chapter 4 ---------------------------------------------------------------------
def attention_settings(spec: ir.Spec, name: str) -> Any:
    a = spec.lookup(name)
    assert isinstance(a, ir.Attention)
    return settings_model("attention", a.settings, spec)


def test_pour_attention_slot_and_training() -> None:
    spec = load("specs/attention/pour.compo")
    ws = space(spec, "pour")
    assert split_names(ws, "train") == ["brown"]
    assert split_names(ws, "holdout") == ["pink", "blue", "white"]
    s = attention_settings(spec, "mug_slot")
    assert s.slots == 1 and s.test == "argmax"
    assert s.proposals.fn == "instance_masks" and s.proposals.kwargs["max"] == 60
    assert py_value(next(x for x in spec.lookup("mug_slot").settings if x.name == "entropy").value, spec).kwargs[  # type: ignore[union-attr]
        "weight"] == pytest.approx(1 / 50000)
    assert s.features.fn == "embedding_features" and str(s.features.args[0]) == "grasp2vec.phi_o"
    trains = {t.name: settings_model("train", t.settings, spec) for t in spec.of_kind(ir.Train)}
    assert trains["attention"].batch == 32
    assert params(setting(block(spec, ir.Train, "attention").settings, "optimizer").value, spec).lr == 0.001  # type: ignore[union-attr,attr-defined]
    assert [str(x) for x in trains["policy"].freeze] == ["mug_slot"]
    assert trains["narrowed"].demos == 6


def test_sweep_two_slots_from_examples() -> None:
    spec = load("specs/attention/sweep.compo")
    s = attention_settings(spec, "sweep_slots")
    assert s.slots == 2
    assert [str(i.args[0]) for i in s.init] == ["objects.orange_fruit", "objects.pan"]
    assert s.features.fn == "color_histogram"
    ws = space(spec)
    assert split_names(ws, "train") == ["orange"]
    evaluate = settings_model("evaluate", spec.of_kind(ir.Evaluate)[0].settings, spec)
    assert [b.fn for b in evaluate.baselines] == ["no_vision"]  # type: ignore[attr-defined]


# ---- Chapter 5 ---------------------------------------------------------------------
def test_bin_object_sets_are_44_seen_and_15_novel() -> None:
    spec = load("specs/grasp2vec/bin.compo")
    ws = space(spec)
    assert [(w.name, ws.split(w)) for w in ws] == [("seen", "train"), ("novel", "holdout")]
    sets = {k: element_params(spec, v.target) for k, v in dov_values(spec, "objects").items()}  # type: ignore[union-attr]
    assert sets["seen"].count() == 44 and sets["novel"].count() == 15
    assert not set(sets["seen"].paths()) & set(sets["novel"].paths())
    assert sets["seen"].per_scene == (1, 6) and sets["seen"].replacement is False
    assert sets["seen"].paths()[0] == "random_urdfs/000/000.urdf"
    universe = universes(spec)[0]
    u = settings_model("universe", universe.settings, spec)
    assert str(u.robot) == "arms.kuka"  # type: ignore[attr-defined]
    assert u.task.fn == "grasp" and u.task.kwargs["goal"] == "instance"  # type: ignore[attr-defined]


def test_bin_data_files_exist_in_pybullet_data() -> None:
    pybullet_data = pytest.importorskip("pybullet_data")
    data = Path(pybullet_data.getDataPath())
    spec = load("specs/grasp2vec/bin.compo")
    files = [*element_params(spec, "seen_objects").paths(), *element_params(spec, "novel_objects").paths(),
             element_params(spec, "bin").file, element_params(spec, "arms.kuka").model]
    missing = [f for f in files if not (data / f).is_file()]
    assert not missing


def test_bin_constraint_heatmap_and_reward() -> None:
    spec = load("specs/grasp2vec/bin.compo")
    (c,) = spec.of_kind(ir.Constraint)
    assert isinstance(c.lhs, ir.BinOp) and c.lhs.op == "-"
    assert [x.fn for x in (c.lhs.left, c.lhs.right, c.rhs)] == ["phi_s", "phi_s", "phi_o"]  # type: ignore[union-attr]
    loss = params(c.loss, spec)  # type: ignore[arg-type]
    assert loss.lambda_ == 0.0005 and loss.symmetric is True  # type: ignore[attr-defined]
    heatmap = spec.lookup("heatmap")
    assert isinstance(heatmap, ir.Let) and isinstance(heatmap.value, ir.Call)
    assert heatmap.value.fn == "dot"
    assert [a.fn for a in heatmap.value.args] == ["phi_o", "phi_s.spatial"]  # type: ignore[union-attr]
    embeddings = {e.name for e in spec.of_kind(ir.Embedding)}
    assert embeddings == {"phi_s", "phi_o"}
    trains = {t.name: settings_model("train", t.settings, spec) for t in spec.of_kind(ir.Train)}
    assert trains["embeddings"].batch == 16
    assert [str(x) for x in trains["embeddings"].constraints] == ["scene_difference"]
    reward = params(setting(block(spec, ir.Train, "grasp2vec_reward").settings, "method").value, spec)  # type: ignore[union-attr,arg-type]
    assert reward.reward.fn == "dot"  # type: ignore[attr-defined]


# ---- Chapter 6 ---------------------------------------------------------------------
def family_size(t: ir.Tasks) -> int:
    assert t.sample and t.length is not None and t.replacement
    n = len(t.items)
    return sum(n ** k for k in range(int(t.length.lo), int(t.length.hi) + 1))


def test_pick_place_420_tasks_of_20_skill_instances() -> None:
    spec = load("specs/cpv/pick_place.compo")
    fams = {t.name: t for t in spec.of_kind(ir.Tasks)}
    train = fams["pick_place_tasks"]
    assert len(train.items) == 20
    assert len(set(train.items)) == 20
    assert family_size(train) == 420
    assert family_size(fams["one_skill"]) == 20 and family_size(fams["two_skills"]) == 400
    kinds = sorted({i.fn for i in train.items})  # type: ignore[union-attr]
    assert kinds == ["sk.PlaceInBox", "sk.PlaceInCorner", "sk.Stack"]
    skills = spec.library["sk"]
    for name in ("PlaceInCorner", "Stack", "PlaceInBox"):
        s = skills.local(name)
        assert isinstance(s, ir.Skill) and s.success
    box = skills.local("PlaceInBox")
    assert [p.expr.fn for p in box.success] == ["in_region", "stacked_on"]  # type: ignore[union-attr]
    state = spec.lookup("object_state")
    assert isinstance(state, ir.Observation)
    assert len(params(state.fields[0].value, spec).elements) == 6  # type: ignore[arg-type,attr-defined]
    policy = module(spec, "policy")
    assert isinstance(policy.inputs[1], ir.BinOp) and policy.inputs[1].op == "-"
    constraints = {c.name: c.loss.fn for c in spec.of_kind(ir.Constraint)}  # type: ignore[union-attr]
    assert constraints == {"imitation": "behavioural_cloning", "homomorphism": "triplet", "paired": "pair"}
    cases = {c.name: c.value.fn for c in spec.of_kind(ir.Evaluate)[0].cases}  # type: ignore[union-attr]
    assert cases == {"one": "sequence", "two": "sequence", "one_plus_one": "compose"}
