"""Hole filling of depth images the way Dex-Net does it before planning (autolab_core's
DepthImage.inpaint): shrink by nearest neighbour, fill each hole from the mean of its valid 3 x 3
neighbours until none is left, grow back bilinearly, and replace only the pixels that were holes."""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage


def inpaint_depth(depth: np.ndarray, rescale: float = 0.5) -> np.ndarray:
    """(h, w) float depth with NaN (or 0) holes -> the same with every hole filled.

    Raises ValueError on an image with no valid pixel at all."""
    depth = np.asarray(depth, np.float32)
    holes = ~np.isfinite(depth) | (depth <= 0)
    if not holes.any():
        return depth.copy()
    if holes.all():
        raise ValueError("inpaint_depth: the depth image has no valid pixel")
    h, w = depth.shape
    small_size = (max(1, round(w * rescale)), max(1, round(h * rescale)))
    small = cv2.resize(np.where(holes, 0, depth), small_size, interpolation=cv2.INTER_NEAREST)
    valid = cv2.resize((~holes).astype(np.uint8), small_size, interpolation=cv2.INTER_NEAREST).astype(bool)
    if not valid.any():  # every kept pixel was a hole: fill at full size instead
        small, valid = np.where(holes, 0, depth), ~holes
    kernel = np.ones((3, 3), np.float32)
    while not valid.all():
        total = ndimage.convolve(np.where(valid, small, 0), kernel, mode="nearest")
        count = ndimage.convolve(valid.astype(np.float32), kernel, mode="nearest")
        grow = ~valid & (count > 0)
        small = np.where(grow, total / np.maximum(count, 1), small)
        valid = valid | grow
    filled = cv2.resize(small.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    return np.where(holes, filled, depth).astype(np.float32)
