"""The built-in vocabulary: every kind a spec can call, with its schema.

Importing this package registers all kinds (see `compodsl.registry`). One
module per area; block schemas (which settings a `universe`, `train`...
block takes) live in `blocks`, the crafting world's kinds in `grid`, and
`table` renders the table of all kinds that `docs/language.md` shows.
"""

from compodsl.vocabulary import (  # noqa: F401
    attention,
    blocks,
    elements,
    evaluation,
    grid,
    layers,
    learning,
    losses,
    observations,
    predicates,
    tasks,
    values,
)
