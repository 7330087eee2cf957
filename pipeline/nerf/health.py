"""Signs of a failed NeRF training that its loss does not show, measured on the training's
occupancy density grid (the field's density, max-sampled per cell) with no network evaluated.
Needs only numpy.

The failure they were made for: a field that leaves part of the table out, making it clear
enough to show what lies under it, and explains those pixels by a haze above the table that
only the views close to it reveal (one training seed in four before the box's floor was made
opaque; benchmarks/history/training.md, "Training over seeds").
"""

from __future__ import annotations

import numpy as np

FLOOR_LAYER = 0.02
"""Metres above the box's floor in which a tabletop capture's table lies."""


def _cell_heights(density: np.ndarray, box: np.ndarray) -> np.ndarray:
    """The z of each layer of cells' centres."""
    return box[0][2] + (np.arange(density.shape[2]) + 0.5) * (box[1][2] - box[0][2]) / density.shape[2]


def floor_coverage(density: np.ndarray, box: np.ndarray, threshold: float, layer: float = FLOOR_LAYER) -> float:
    """Share of the box's floor plan whose column holds a cell of `density` (gx, gy, gz) over
    `box` [[min], [max]] denser than `threshold` within `layer` (world units) of the floor: 1
    where the table spans the box's floor."""
    box = np.asarray(box, np.float64)
    near = _cell_heights(density, box) < box[0][2] + max(layer, (box[1][2] - box[0][2]) / density.shape[2])
    return float((density[:, :, near] > threshold).any(axis=2).mean())


def footprint(density: np.ndarray, box: np.ndarray, threshold: float, above: float = 0.025) -> float:
    """Share of the box's floor plan whose column holds a cell denser than `threshold` at least
    `above` (world units) over the box's floor: what stands on the table, and what floats."""
    box = np.asarray(box, np.float64)
    return float((density[:, :, _cell_heights(density, box) >= box[0][2] + above] > threshold).any(axis=2).mean())
