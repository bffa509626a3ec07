"""Labelled image grids: the world renders of `compodsl render` and the final
frames of `compodsl run` (Fig 3.5, Fig 3.9) are tiled the same way; and how
far an element stands out from what is around it in a camera's image."""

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


def contrast(rgb: np.ndarray, segmentation: np.ndarray, element: int, background: int, margin: int = 3) -> float:
    """Mean absolute difference (grey levels, averaged over RGB) between the pixels
    of segment `element` and those of segment `background` within `margin` pixels
    of them: whether an image policy can see the element at all (a white target on
    a near-white floor scores about 20; docs/results/chapter3.md, Table 3.2)."""
    rows, cols = np.nonzero(segmentation == element)
    if not len(rows):
        raise ValueError(f"segment {element} is not in the image")
    box = (slice(max(int(rows.min()) - margin, 0), int(rows.max()) + margin + 1),
           slice(max(int(cols.min()) - margin, 0), int(cols.max()) + margin + 1))
    around = rgb[box][segmentation[box] == background]
    if not len(around):
        raise ValueError(f"no pixel of segment {background} within {margin} pixels of segment {element}")
    inside = rgb[segmentation == element].astype(float).mean(axis=0)
    return float(np.abs(inside - around.astype(float).mean(axis=0)).mean())
