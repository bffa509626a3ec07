"""String literals: escapes decode one by one; non-ASCII text beside them survives."""

import pytest

import compodsl


@pytest.mark.parametrize(
    ("literal", "value"),
    [
        (r'"plain é"', "plain é"),
        (r'"é\n"', "é\n"),
        (r'"tab\there"', "tab\there"),
        (r'"\u00e9\x41"', "éA"),
        (r'"quote \" and backslash \\"', 'quote " and backslash \\'),
        (r'"unknown \q stays"', "unknown \\q stays"),
    ],
)
def test_string_value(literal: str, value: str) -> None:
    spec = compodsl.parse(f"compodsl 1\nlet s = {literal}\n")
    assert spec.decls[0].value.value == value  # type: ignore[union-attr]
    assert compodsl.parse(compodsl.format(spec)) == spec
