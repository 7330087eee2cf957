"""Checks and fits of rigid and similarity transforms."""

from __future__ import annotations

import numpy as np


def rigid_problem(m: np.ndarray, tol: float = 1e-4) -> str | None:
    """Why a 4x4 matrix is not a rigid transform (rotation and translation), or None."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4):
        return f"is {m.shape[0]}x{m.shape[1] if m.ndim > 1 else 1}, not 4x4"
    if not np.all(np.isfinite(m)):
        return "has NaN or infinite entries"
    if not np.allclose(m[3], [0, 0, 0, 1], atol=tol):
        return f"bottom row is {m[3].tolist()}, not [0, 0, 0, 1]"
    r = m[:3, :3]
    err = np.abs(r.T @ r - np.eye(3)).max()
    if err > tol:
        return f"rotation part is not orthonormal (|R^T R - I| = {err:.2g}; scaled or sheared?)"
    if np.linalg.det(r) < 0:
        return "rotation part is a reflection (determinant -1)"
    return None


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising sum |s R src_i + t - dst_i|^2 (Umeyama 1991); (n, 3) points, n >= 3."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    s_fix = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_fix[2, 2] = -1
    rot = u @ s_fix @ vt
    var = (a ** 2).sum() / len(src)
    scale = float(np.trace(np.diag(d) @ s_fix) / var)
    return scale, rot, mu_d - scale * rot @ mu_s


def rotation_error_deg(r1: np.ndarray, r2: np.ndarray) -> float:
    c = (np.trace(r1.T @ r2) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
