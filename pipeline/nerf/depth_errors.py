"""A depth map against a synthetic scene's ground truth: errors, holes and false surfaces, on the
transparent objects' pixels and on every pixel that has a surface. Needs only numpy."""

from __future__ import annotations

import numpy as np

FALSE_SURFACE = 0.01
"""A depth more than this (metres) in front of the truth is a false surface; more than this
behind it, the depth has missed the surface and sees what lies behind (through glass: the table)."""


def transparent_pixels(first: np.ndarray, opaque: np.ndarray) -> np.ndarray:
    """Pixels whose first surface is glass: something opaque lies behind it, or nothing does."""
    return np.isfinite(first) & ~(np.isfinite(opaque) & (np.abs(first - opaque) < 1e-5))


def depth_errors(depth: np.ndarray, first: np.ndarray, opaque: np.ndarray) -> dict[str, float | None]:
    """Errors of `depth` against the first-surface truth `first` (NaN where the ray meets nothing),
    with `opaque` the first opaque surface's depth, all (h, w) metres. Errors in millimetres over
    the pixels where both have a depth; of the pixels where the truth has one, the fractions of
    holes (NaN), of see-through depths (more than 1 cm behind the truth), of both together (the
    surface missing from the depth map) and of false surfaces (more than 1 cm in front). None
    where a set of pixels is empty."""
    out: dict[str, float | None] = {}
    glass = transparent_pixels(first, opaque)
    for name, region in (("transparent", glass), ("all", np.isfinite(first))):
        truth = first[region]
        pred = depth[region]
        found = np.isfinite(pred)
        err = np.abs(pred[found] - truth[found])
        out[f"pixels_{name}"] = int(region.sum())
        out[f"mean_abs_error_mm_{name}"] = float(1000 * err.mean()) if err.size else None
        out[f"median_abs_error_mm_{name}"] = float(1000 * np.median(err)) if err.size else None
        n = max(truth.size, 1)
        holes = float(1 - found.mean()) if truth.size else None
        behind = float((pred[found] > truth[found] + FALSE_SURFACE).sum() / n) if truth.size else None
        out[f"hole_fraction_{name}"] = holes
        out[f"see_through_fraction_{name}"] = behind
        out[f"missing_fraction_{name}"] = holes + behind if truth.size else None
        out[f"false_surface_fraction_{name}"] = (float((pred[found] < truth[found] - FALSE_SURFACE).sum() / n)
                                                 if truth.size else None)
    return out
