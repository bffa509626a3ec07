"""JSON specs: round trip, validation diagnostics at JSON pointers, same checks as .compo."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

import compodsl
from compodsl.cli import app
from compodsl.errors import CompoError
from compodsl.jsonio import json_schema, spec_from_json, spec_to_json

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted((ROOT / "specs").rglob("*.compo"))
SMALL = """compodsl 1
element blk = block(size = 0.2)
dov task { red = reach(target = blk) }
let r = -2 * (1 + 0.5)
"""


def _errors(text: str) -> list[compodsl.Diagnostic]:
    with pytest.raises(CompoError) as info:
        spec_from_json(text, "x.json")
    return info.value.diagnostics


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(ROOT)))
def test_shipped_specs_round_trip_through_json(path: Path) -> None:
    spec = compodsl.load(path)
    back = spec_from_json(spec_to_json(spec), path.with_suffix(".json").name)
    assert back == spec
    assert json.loads(spec_to_json(back)) == json.loads(spec_to_json(spec))


def test_json_excludes_spans_and_keeps_every_field() -> None:
    data = json.loads(spec_to_json(compodsl.parse(SMALL)))
    assert "span" not in json.dumps(data)
    assert data["decls"][0] == {
        "kind": "element", "role": "element", "name": "blk",
        "value": {"kind": "call", "fn": "block", "args": [], "declared": False,
                  "kwargs": [{"kind": "kwarg", "name": "size", "value": {"kind": "number", "value": 0.2}}]},
    }


def test_nodes_from_json_carry_spans_into_the_json_text() -> None:
    text = spec_to_json(compodsl.parse(SMALL))
    spec = spec_from_json(text, "x.json")
    value = spec.decls[1].values[0].value  # type: ignore[union-attr]
    assert value.span is not None and value.span.file == "x.json"
    assert text.splitlines()[value.span.line - 1].strip().startswith('"value"')


def test_invalid_json_text() -> None:
    [d] = _errors('{"kind": "spec",\n "decls": [}')
    assert (d.code, d.span.line, d.span.column) == ("E070", 2, 12)  # type: ignore[union-attr]


def test_missing_field_points_at_the_object() -> None:
    text = spec_to_json(compodsl.parse(SMALL)).replace('"name": "blk",', "", 1)
    [d] = _errors(text)
    assert d.code == "E071"
    assert d.message == "/decls/0: missing required field `name` of `element`"
    assert text.splitlines()[d.span.line - 1].strip() == "{"  # type: ignore[union-attr]


def test_unknown_field_gets_a_suggestion() -> None:
    text = spec_to_json(compodsl.parse(SMALL)).replace('"role"', '"rol"', 1)
    diags = {d.code: d for d in _errors(text)}
    assert diags["E072"].message == "/decls/0/rol: unknown field `rol` of `element`"
    assert diags["E072"].hint == "did you mean `role`?"
    assert "E071" in diags  # and `role` is now missing


def test_unknown_kind_tag() -> None:
    text = spec_to_json(compodsl.parse(SMALL)).replace('"kind": "number"', '"kind": "numbr"', 1)
    [d] = _errors(text)
    assert d.code == "E073"
    assert d.message == "/decls/0/value/kwargs/0/value: unknown kind `numbr`"
    assert d.hint == "did you mean `number`?"


def test_wrong_type_points_at_the_value() -> None:
    text = spec_to_json(compodsl.parse(SMALL)).replace('"value": 0.2', '"value": "big"', 1)
    [d] = _errors(text)
    assert d.code == "E074"
    assert d.message.startswith("/decls/0/value/kwargs/0/value/value: ")
    assert d.message.endswith('found "big"')
    line = text.splitlines()[d.span.line - 1]  # type: ignore[union-attr]
    assert line[d.span.column - 1:].startswith('"big"')  # type: ignore[union-attr]


def test_values_the_language_cannot_write() -> None:
    data = json.loads(spec_to_json(compodsl.parse(SMALL)))
    data["decls"].append({"kind": "let", "name": "bad", "value": {"kind": "range", "lo": -1, "hi": 2}})
    [d] = _errors(json.dumps(data))
    assert d.code == "E075"
    assert d.message.startswith("/decls/3/value/lo: range bounds")


def test_semantic_errors_are_the_same_as_for_compo_and_map_to_pointers() -> None:
    data = json.loads(spec_to_json(compodsl.parse(SMALL)))
    data["decls"][1]["values"][0]["value"]["kwargs"][0]["value"]["target"] = "blok"
    data["decls"][0]["value"]["kwargs"][0]["name"] = "sise"
    text = json.dumps(data, indent=2)
    diags = sorted(_errors(text), key=lambda d: d.code)
    assert [d.code for d in diags] == ["E101", "E202"]  # not also E204 for the unknown name's type
    assert diags[0].message == "/decls/1/values/0/value/kwargs/0/value/target: unknown name `blok`"
    assert diags[0].hint == "did you mean `blk`?"
    assert text.splitlines()[diags[0].span.line - 1].strip() == '"target": "blok",'  # type: ignore[union-attr]
    assert diags[1].message == "/decls/0/value/kwargs/0/name: unknown parameter `sise` for `block`"
    # the same mistakes in DSL text give the same diagnostics
    with pytest.raises(CompoError) as info:
        compodsl.parse(compodsl.format(compodsl.parse(SMALL)).replace("target = blk", "target = blok")
                       .replace("size =", "sise ="))
    dsl = sorted(info.value.diagnostics, key=lambda d: d.code)
    assert [d.code for d in dsl] == [d.code for d in diags]
    assert [d.message for d in dsl] == [d.message.split(": ", 1)[1] for d in diags]


def test_keyword_names_that_do_not_read_back_are_refused() -> None:
    data = json.loads(spec_to_json(compodsl.parse(SMALL)))
    data["decls"][2]["name"] = "dov"
    data["decls"][2] = {"kind": "universe", "name": "u", "dovs": [{"kind": "ref", "target": "task"}],
                        "settings": [{"kind": "setting", "name": "holdout", "value": {"kind": "number", "value": 1}}]}
    diags = _errors(json.dumps(data))
    assert {d.code for d in diags} == {"E075"}
    assert diags[0].message.startswith("/decls/2: ")


def test_load_and_check_read_json_files_with_imports(tmp_path: Path) -> None:
    (tmp_path / "compodsl.toml").write_text("")
    (tmp_path / "lib.compo").write_text("compodsl 1\nelement blk = block(size = 0.2)\n")
    main = 'compodsl 1\nimport "lib.compo"\ndov task { red = reach(target = lib.blk) }\n'
    spec = compodsl.parse(main)
    (tmp_path / "main.json").write_text(spec_to_json(spec))
    loaded = compodsl.load(tmp_path / "main.json")
    assert loaded == spec
    assert loaded.lookup("lib.blk") is not None
    runner = CliRunner()
    out = runner.invoke(app, ["check", str(tmp_path / "main.json")])
    assert out.exit_code == 0, out.output
    (tmp_path / "main.json").write_text(spec_to_json(spec).replace("lib.blk", "lib.blok"))
    out = runner.invoke(app, ["check", str(tmp_path / "main.json")])
    assert out.exit_code == 1
    [report] = [line for line in out.output.splitlines() if "error[E107]" in line]
    line = int(report.split(":")[1])
    ref = (tmp_path / "main.json").read_text().splitlines()[line - 1:line + 2]  # the ref object starts there
    assert ref[0].rstrip().endswith("{") and '"target": "lib.blok"' in ref[1] + ref[2]


def test_schema_describes_what_spec_to_json_writes() -> None:
    schema = json_schema()
    data = json.loads(spec_to_json(compodsl.parse(SMALL)))
    defs = schema["$defs"]

    def check(value: object, node: dict[str, object]) -> None:
        """Enough of JSON Schema to follow refs, unions and objects."""
        if "$ref" in node:
            check(value, defs[str(node["$ref"]).rsplit("/", 1)[-1]])
            return
        if "oneOf" in node or "anyOf" in node:
            options = node.get("oneOf") or node.get("anyOf")
            assert isinstance(options, list)
            errors = 0
            for option in options:
                try:
                    check(value, option)
                except AssertionError:
                    errors += 1
            assert errors < len(options), (value, node)
            return
        if node.get("type") == "object":
            assert isinstance(value, dict)
            props = node.get("properties", {})
            assert isinstance(props, dict)
            assert set(value) <= set(props), (set(value) - set(props))
            for k, v in value.items():
                check(v, props[k])
        elif node.get("type") == "array":
            assert isinstance(value, list)
            for v in value:
                check(v, node.get("items", {}))  # type: ignore[arg-type]
        elif "const" in node:
            assert value == node["const"]

    check(data, schema)
