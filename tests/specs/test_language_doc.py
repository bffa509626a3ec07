"""docs/language.md cannot rot: its examples parse and its table of kinds
lists exactly the registered kinds."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import compodsl
from compodsl import registry
from compodsl.vocabulary.table import kinds_table, listed_kinds

DOC = Path(__file__).resolve().parents[2] / "docs" / "language.md"
EXAMPLES = re.findall(r"```compo\n(.*?)```", DOC.read_text(encoding="utf-8"), re.S)


def test_the_document_has_examples_for_every_construct() -> None:
    text = "\n".join(EXAMPLES)
    for construct in ("import", "let", "robot", "element", "camera", "scene", "observation", "cost", "dov",
                      "universe", "holdout", "split =", "arch", "module", "embedding", "spatial_map",
                      "attention", "constraint", "skill", "success", "rule", "tasks", "sample", "train",
                      "budget", "evaluate", "case", "#"):
        assert construct in text, construct


@pytest.mark.parametrize("index", range(len(EXAMPLES)))
def test_every_example_parses(index: int) -> None:
    example = EXAMPLES[index]
    assert example.startswith("compodsl 1\n")
    compodsl.parse(example, f"docs/language.md#example{index}")


def test_kinds_table_lists_exactly_the_registered_kinds() -> None:
    listed = listed_kinds(DOC.read_text(encoding="utf-8"))
    registered = {(k.name, k.role) for k in registry.kinds()}
    assert listed == registered, (
        "docs/language.md's kinds table is stale; run `python -m compodsl.vocabulary.table docs/language.md`"
        f" (missing: {sorted(registered - listed)}, extra: {sorted(listed - registered)})")


def test_generated_table_round_trips() -> None:
    assert listed_kinds(kinds_table()) == {(k.name, k.role) for k in registry.kinds()}


def test_the_universe_example_splits_as_the_text_says() -> None:
    from compodsl.worlds import WorldSpace, universes

    (example,) = [e for e in EXAMPLES if "universe reach_listed" in e]
    spec = compodsl.parse(example, "docs/language.md#universes")
    held = {u.name: [w.name for w in WorldSpace(spec, u).iter_split("holdout")] for u in universes(spec)}
    assert held == {"reach": ["arm4/black"], "reach_rule": ["arm4/black"], "reach_listed": ["arm4/black"]}
