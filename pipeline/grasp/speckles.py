"""Speckle removal: small patches of depth that stand apart from everything around them, as a
NeRF's floaters do (a few dozen pixels of density hanging in the air), would otherwise look like
small, easy objects to a grasp planner. Depth cameras' drivers filter the same way."""

from __future__ import annotations

import cv2
import numpy as np


def remove_speckles(depth: np.ndarray, max_pixels: int, max_step: float = 0.01) -> tuple[np.ndarray, int]:
    """(depth with NaN where a speckle was, pixels removed). A speckle is a 4-connected patch of
    at most `max_pixels` pixels within which neighbours differ by at most `max_step` metres and
    which differs from every neighbour outside it by more (OpenCV's filterSpeckles, on
    millimetres)."""
    if max_pixels <= 0:
        return depth, 0
    valid = np.isfinite(depth)
    mm = np.where(valid, np.clip(np.round(depth * 1000.0), 1, 32767), 0).astype(np.int16)
    cv2.filterSpeckles(mm, 0, int(max_pixels), max(1, int(round(max_step * 1000.0))))
    removed = valid & (mm == 0)
    return np.where(removed, np.nan, depth).astype(depth.dtype), int(removed.sum())
