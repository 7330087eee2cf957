"""Scoring a rendered view: PSNR against a reference image, and the expected depth against the
ground truth of a synthetic scene on its opaque surfaces. Needs only numpy."""

from __future__ import annotations

import math

import numpy as np

from pipeline.cameras import pixel_directions


def psnr(rgb: np.ndarray, reference: np.ndarray) -> float:
    """PSNR in dB of a render (clipped to [0, 1]) against a reference in [0, 1]."""
    mse = float(((np.clip(rgb, 0, 1) - reference) ** 2).mean())
    return -10 * math.log10(max(mse, 1e-12))


def expected_z_depth(dist: np.ndarray, opacity: np.ndarray, intrinsics, width: int, height: int) -> np.ndarray:
    """(h, w) z-depth of the expected termination given that the ray ended in the box (D / A),
    from render_view's distance along the unit ray and its opacity."""
    fx, fy, cx, cy = intrinsics
    rays = pixel_directions(width, height, fx, fy, cx, cy)
    return dist / np.maximum(opacity, 1e-6) / np.linalg.norm(rays, axis=-1)


def opaque_depth_errors(z: np.ndarray, opacity: np.ndarray, first: np.ndarray, opaque: np.ndarray) -> np.ndarray:
    """|z - truth| on pixels whose first surface is opaque (ground-truth first-surface depth
    equals opaque depth) and that the field renders as mostly opaque (opacity > 0.5)."""
    sel = np.isfinite(opaque) & (first == opaque) & (opacity > 0.5)
    return np.abs(z[sel] - opaque[sel])
