"""Golden diagnostics: coverage, cycles, shapes, patterns, arithmetic."""

from __future__ import annotations

import pytest
from compiler_helpers import check_golden

from compodsl.errors import CompoError, SourceMap
from compodsl.passes import run
from compodsl.resolve import Loader

CASES = {
    "coverage_gap": "E310",
    "cycle": "E322",
    "shape_mismatch": "E331",
    "concat_mismatch": "E337",
    "bad_pattern": "E113",
    "bad_listed_world": "E113",
    "bad_obs_field": "E335",
    "arithmetic_mismatch": "E341",
    "task_reads": "E442",
}


def rendered(name: str) -> tuple[str, list[str]]:
    sources = SourceMap()
    spec = Loader(sources=sources).load(__import__("pathlib").Path(f"tests/compiler/specs/{name}.compo"))
    assert spec is not None
    with pytest.raises(CompoError) as e:
        run(spec)
    return "\n".join(d.render(sources) for d in e.value.diagnostics) + "\n", [d.code for d in e.value.diagnostics]


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden(name: str) -> None:
    text, codes = rendered(name)
    assert CASES[name] in codes
    check_golden(f"{name}.txt", text)


def test_listed_worlds_are_checked_at_their_names() -> None:
    """`worlds = [...]` of train and evaluate blocks: each misspelt or short world name is
    reported at its own string, with the nearest value."""
    text, codes = rendered("bad_listed_world")
    assert codes == ["E113", "E110", "E113"]
    assert "world `arm2/blu`: dov `task` has no value `blu`" in text and "did you mean `blue`?" in text
    assert "world `arm3` names 1 value(s) but universe `reach` has 2 dov(s)" in text
    assert "world `arm4/green`: dov `robot` has no value `arm4`" in text


def test_a_misspelt_observation_field_is_offered_the_nearest() -> None:
    text, _ = rendered("bad_obs_field")
    assert "hint: did you mean `targets`? its fields: qpos, qvel, ee, targets" in text


def test_coverage_names_world_module_and_fix() -> None:
    text, _ = rendered("coverage_gap")
    assert "held-out world `arm3/red`" in text and "`robot[arm3]`" in text and "hint: train a world" in text


def test_cycle_lists_every_module_with_its_span() -> None:
    text, _ = rendered("cycle")
    for n, line in (("planner", 46), ("task", 47), ("robot", 48)):
        assert f"`{n}` at tests/compiler/specs/cycle.compo:{line}:1" in text


def test_shape_mismatch_names_both_worlds() -> None:
    text, _ = rendered("shape_mismatch")
    assert "width 2 in world `arm2/red` but width 3 in world `arm3/red`" in text
