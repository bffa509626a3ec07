"""Declarations span their whole text: an editor highlighting a module or an
embedding from a diagnostic covers it up to its closing brace."""

from __future__ import annotations

import pytest

from compodsl import parser

SRC = """compodsl 1
module task[task](obs.blocks) -> z {
  dense 80 -> relu
}
embedding phi(x) {
  dense 8
}
module robot[robot](z) -> action = nets.head
"""


@pytest.mark.parametrize("index,start,end", [(0, (2, 1), (4, 2)), (1, (5, 1), (7, 2)), (2, (8, 1), (8, 45))])
def test_module_and_embedding_spans_reach_their_end(index: int, start: tuple[int, int], end: tuple[int, int]) -> None:
    d = parser.parse_source(SRC, "t.compo").decls[index]
    assert (d.span.line, d.span.column) == start
    assert (d.span.end_line, d.span.end_column) == end
