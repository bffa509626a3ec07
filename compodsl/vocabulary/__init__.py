"""The built-in vocabulary: every kind a spec can call, with its schema.

Importing this package registers all kinds (see `compodsl.registry`). One
module per area; block schemas (which settings a `universe`, `train`...
block takes) live in `blocks`. The crafting world's kinds live in `grid`
(its own module, registered the same way when present).
"""

from importlib import import_module
from importlib.util import find_spec

from compodsl.vocabulary import (  # noqa: F401
    attention,
    blocks,
    elements,
    evaluation,
    layers,
    learning,
    losses,
    observations,
    predicates,
    tasks,
    values,
)

if find_spec("compodsl.vocabulary.grid") is not None:
    import_module("compodsl.vocabulary.grid")
