"""Labelled image grids: the world renders of `compodsl render` and the final
frames of `compodsl run` (Fig 3.5, Fig 3.9) are tiled the same way."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def tile(tiles: Sequence[tuple[str, np.ndarray]], columns: int) -> np.ndarray:
    """Images (H, W, 3) in a grid of at most `columns` across, each under its label, on white."""
    from PIL import Image, ImageDraw

    h, w = tiles[0][1].shape[:2]
    label, gap = 18, 4
    cols = min(columns, len(tiles))
    rows = -(-len(tiles) // cols)
    canvas = Image.new("RGB", (cols * (w + gap), rows * (h + label + gap)), "white")
    draw = ImageDraw.Draw(canvas)
    for k, (name, img) in enumerate(tiles):
        x, y = (k % cols) * (w + gap), (k // cols) * (h + label + gap)
        canvas.paste(Image.fromarray(img).resize((w, h)), (x, y + label))
        draw.text((x + 4, y + 3), name, fill="black")
    return np.asarray(canvas)


def png(image: np.ndarray) -> bytes:
    """An image as PNG bytes (for atomic writes)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()
