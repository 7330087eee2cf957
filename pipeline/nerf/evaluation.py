"""Scoring a rendered view: PSNR and SSIM against a reference image, and the expected depth against
the ground truth of a synthetic scene on its opaque surfaces. Needs only numpy (and scipy for SSIM)."""

from __future__ import annotations

import math

import numpy as np

from pipeline.cameras import pixel_directions


def psnr(rgb: np.ndarray, reference: np.ndarray) -> float:
    """PSNR in dB of a render (clipped to [0, 1]) against a reference in [0, 1]."""
    mse = float(((np.clip(rgb, 0, 1) - reference) ** 2).mean())
    return -10 * math.log10(max(mse, 1e-12))


def ssim(rgb: np.ndarray, reference: np.ndarray) -> float:
    """SSIM (Wang et al. 2004, as NeRF papers report it: Gaussian window of sigma 1.5 truncated at
    11 pixels, K1 = 0.01, K2 = 0.03, data range 1) of a render (clipped to [0, 1]) against a
    reference, both (h, w, 3) in [0, 1] (or (h, w)): the mean over channels and over the pixels a
    whole window covers."""
    from scipy.ndimage import gaussian_filter

    x = np.clip(np.asarray(rgb, np.float64), 0, 1)
    y = np.asarray(reference, np.float64)
    if x.shape != y.shape:
        raise ValueError(f"ssim: render {x.shape} and reference {y.shape} differ in shape")
    if x.ndim == 2:
        x, y = x[..., None], y[..., None]
    c1, c2, pad = 0.01 ** 2, 0.03 ** 2, 5

    def blur(img):
        return gaussian_filter(img, 1.5, truncate=3.5, mode="reflect")

    scores = []
    for c in range(x.shape[2]):
        a, b = x[..., c], y[..., c]
        mu_a, mu_b = blur(a), blur(b)
        var_a = blur(a * a) - mu_a ** 2
        var_b = blur(b * b) - mu_b ** 2
        cov = blur(a * b) - mu_a * mu_b
        s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))
        scores.append(s[pad:-pad, pad:-pad].mean() if min(s.shape) > 2 * pad else s.mean())
    return float(np.mean(scores))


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
