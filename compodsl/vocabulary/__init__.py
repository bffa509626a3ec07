"""The built-in vocabulary: every kind a spec can call, with its schema.

Importing this package registers all kinds (see `compodsl.registry`). One
module per area; block schemas (which settings a `universe`, `train`...
block takes) live in `blocks`.
"""

from compodsl.vocabulary import (  # noqa: F401
    blocks,
    elements,
    layers,
    learning,
    observations,
    tasks,
    values,
)
