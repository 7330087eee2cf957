"""Contact sheets: a grid of labelled images, and false-colour depth maps to put in them."""

from __future__ import annotations

import cv2
import numpy as np


def colorize_depth(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB (turbo, near = red); NaN holes are black."""
    valid = np.isfinite(depth)
    if not valid.any():
        return np.zeros((*depth.shape, 3), np.uint8)
    lo = float(np.nanmin(depth)) if lo is None else lo
    hi = float(np.nanmax(depth)) if hi is None else hi
    x = np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1)
    x = np.where(valid, 1.0 - x, 0.0)
    rgb = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


def contact_sheet(images: list[np.ndarray], labels: list[str], columns: int = 4, cell_width: int = 320) -> np.ndarray:
    """Images (uint8 RGB, any sizes) scaled to one width and tiled with a caption under each."""
    cells = []
    for img, label in zip(images, labels):
        h = int(round(img.shape[0] * cell_width / img.shape[1]))
        cell = cv2.resize(img, (cell_width, h), interpolation=cv2.INTER_AREA)
        caption = np.full((22, cell_width, 3), 255, np.uint8)
        cv2.putText(caption, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cells.append(np.vstack([cell, caption]))
    height = max(c.shape[0] for c in cells)
    cells = [np.vstack([c, np.full((height - c.shape[0], cell_width, 3), 255, np.uint8)]) for c in cells]
    while len(cells) % columns:
        cells.append(np.full_like(cells[0], 255))
    rows = [np.hstack(cells[i:i + columns]) for i in range(0, len(cells), columns)]
    return np.vstack(rows)
