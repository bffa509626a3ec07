"""The built-in vocabulary: every kind is documented, and schemas refuse what
is physically meaningless, with the diagnostic at the parameter."""

from __future__ import annotations

import pytest

import compodsl
from compodsl import registry


def test_every_kind_has_its_own_docstring() -> None:
    undocumented = [k.name for k in registry.kinds() if not (k.schema.__dict__.get("__doc__") or "").strip()]
    assert not undocumented


def test_kind_names_are_unique_across_roles() -> None:
    names = [k.name for k in registry.kinds()]
    assert len(names) == len(set(names))
    with pytest.raises(ValueError, match="already registered"):
        registry.register("layer", "dense")(type("Other", (registry.Params,), {}))


def test_positional_names_are_fields() -> None:
    for k in registry.kinds():
        assert set(k.positional) <= set(k.schema.model_fields), k.name


def test_settings_schemas_exist_for_every_block() -> None:
    for block in ("scene", "universe", "attention", "rule", "skill", "tasks", "train", "evaluate"):
        assert registry.get(f"{block}:settings") is not None, block


def diagnostics(text: str) -> list[compodsl.Diagnostic]:
    with pytest.raises(compodsl.CompoError) as err:
        compodsl.parse("compodsl 1\n" + text, "bad.compo")
    return err.value.diagnostics


@pytest.mark.parametrize(("text", "column", "message"), [
    ('element a = urdf_object(file = "../etc/passwd")', 25,
     'parameter `file` of `urdf_object`: expected a path inside the data folder (no empty, `.` or `..` parts)'),
    ('element a = urdf_object(file = "/abs/model.urdf")', 25,
     'parameter `file` of `urdf_object`: expected a path relative to the data folder, found "/abs/model.urdf"'),
    ('element a = object_set(files = "random_urdfs/{id:03d}/{id:03d}.urdf", ids = 0..3, per_scene = 1..6)', 83,
     "parameter `per_scene` of `object_set`: expected at most 4 objects per scene"),
    ('element a = object_set(files = "random_urdfs/000/000.urdf", ids = 0..3)', 24,
     "parameter `files` of `object_set`: expected a template with `{id}`"),
    ('element a = drawer(slide = "diagonal")', 20,
     "parameter `slide` of `drawer`: expected 'horizontal' or 'vertical'"),
    ('element a = hole(width = 0.2, marker_size = 0.1)', 31,
     "parameter `marker_size` of `hole`: expected a marker at least as wide as the opening (0.2), found 0.1"),
    ('element a = block(place = rgba(1, 0, 0, 1))', 19,
     "parameter `place` of `block` does not accept `rgba(...)`, a value"),
    ('dov t { a = reach(target = obs.image) }', 19,
     "parameter `target` of `reach`: expected the name of an element (or a skill parameter), found `obs.image`"),
    ('element a = cube(size = -0.05)', 18, "parameter `size` of `cube`: expected a positive number"),
    ('element a = block(color = rgba(1.5, 0, 0, 1))', 32, "parameter `r` of `rgba`: expected a number in [0, 1], found 1.5"),
    ('element a = object_set(files = "x/{id}.urdf", ids = [3, 3])', 47, "expected distinct object ids, found [3, 3]"),
    ('element a = box(size = [0.1, 0, 0.1])', 17, "parameter `size` of `box`: expected positive sizes"),
    ('robot a = planar_arm(links = [])', 22, "parameter `links` of `planar_arm`: expected 1 to 12 link lengths"),
    ('camera c = camera(near = 1.0, far = 0.5)', 31, "expected `far` beyond `near` (1.0), found 0.5"),
    ('element a = object_set(files = "x/{id}.urdf", ids = 5..2)', 47,
     "expected a range whose low end is not above its high end, found 5..2"),
])
def test_schema_refuses_at_the_parameter(text: str, column: int, message: str) -> None:
    (d,) = [d for d in diagnostics(text) if d.code == "E204"]
    assert d.span is not None and (d.span.line, d.span.column) == (2, column)
    assert message in d.message


def test_attention_needs_one_example_per_slot() -> None:
    (d,) = diagnostics(
        "camera c = camera()\nelement o = ball()\n"
        "attention s { slots = 2 proposals = instance_masks(c) features = color_histogram() init = [example(o)] }")
    assert d.code == "E204" and d.message == "setting `init` of `attention`: expected one example per slot (2), found 1"
    assert d.span is not None and (d.span.line, d.span.column) == (4, 84)


def test_budget_settings_are_checked_against_the_train_schema() -> None:
    (d,) = diagnostics("train { batch = 25 budget quick { demoes = 2 } }")
    assert d.code == "E202" and "unknown" in d.message and "`demoes`" in d.message
    assert d.hint is not None and "demos" in d.hint


def test_npairs_lambda_is_spelled_lambda() -> None:
    spec = compodsl.parse(
        "compodsl 1\nembedding f(x) { dense 4 }\n"
        "constraint c: f(obs.a) ~ f(obs.b) loss npairs(lambda = 0.0005)\n")
    from compodsl import ir
    from compodsl.evaluate import params

    (c,) = spec.of_kind(ir.Constraint)
    assert params(c.loss, spec).lambda_ == 0.0005  # type: ignore[attr-defined]
