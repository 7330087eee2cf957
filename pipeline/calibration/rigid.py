"""Checks and fits of rigid and similarity transforms."""

from __future__ import annotations

import numpy as np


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


def frame_similarity(src: np.ndarray, dst: np.ndarray, iterations: int = 100) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) that best maps the camera-to-world poses `src` (n, 4, 4) onto `dst`: R a mean
    of the cameras' relative orientations (dst R_i src R_i^T), then s and t fitting s R src_i + t
    to dst_i over their centres; n >= 2.

    The fit is robust: least absolute deviations, by reweighting (each camera weighted by one
    over its residual, its turn and its centre's distance each measured against their medians,
    so a camera twice the median's error counts half). A calibration's pose errors have a long
    tail (on the default scene's board poses: median 1.1 mm, a few of 4-6 mm), and equal weights
    let those few set the frame: the true cameras, mapped by the inverse of the least-squares
    fit to their board poses, kept 0.54-0.61 mm of frame error on three arrangements, by this
    fit's 0.27-0.41 mm (benchmarks/history/calibration_and_poses.md, "A robust frame").

    A board's cameras are better turned than placed: a pose from a few markers trades a turn of
    its centre about the markers against its orientation, and on the grid's arrangements the
    calibrated centres were turned 0.07-0.08 degrees about the scene all together while the
    orientations' mean was 0.02-0.03 degrees off (benchmarks/history/calibration_and_poses.md,
    "The held frame turned by the cameras' orientations"). `similarity` of the centres alone
    takes the first."""
    from scipy.spatial.transform import Rotation

    src, dst = np.asarray(src, float), np.asarray(dst, float)
    relative = Rotation.from_matrix(dst[:, :3, :3] @ np.transpose(src[:, :3, :3], (0, 2, 1)))
    a_all, b = src[:, :3, 3], dst[:, :3, 3]
    weight = np.ones(len(src))
    for _ in range(max(1, iterations)):
        turn = relative.mean(weights=weight)
        a = a_all @ turn.as_matrix().T
        a0 = weight @ a / weight.sum()
        b0 = weight @ b / weight.sum()
        scale = float((weight[:, None] * (a - a0) * (b - b0)).sum()
                      / max((weight[:, None] * (a - a0) ** 2).sum(), 1e-300))
        shift = b0 - scale * a0
        angle = (turn.inv() * relative).magnitude()
        distance = np.linalg.norm(scale * a + shift - b, axis=1)
        residual = np.hypot(angle / max(np.median(angle), 1e-300), distance / max(np.median(distance), 1e-300))
        # One over the residual, capped at 20 times a median camera's weight (an L1 fit's
        # reweighting, kept finite for cameras that fit exactly).
        new = 1.0 / np.maximum(residual, 0.05 * max(np.median(residual), 1e-300))
        new /= new.max()
        if np.abs(new - weight).max() < 1e-9:
            break
        weight = new
    return scale, turn.as_matrix(), shift


def moved_by_similarity(c2w: np.ndarray, scale: float, rot: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Camera-to-world poses (n, 4, 4) moved by the similarity x -> scale rot x + shift: each
    camera turned by rot and its centre mapped (a copy, float64)."""
    out = np.array(c2w, np.float64)
    out[:, :3, :3] = rot @ out[:, :3, :3]
    out[:, :3, 3] = scale * out[:, :3, 3] @ rot.T + shift
    return out


def rotation_angles_deg(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Degrees between rotation matrices, pair by pair ((n, 3, 3) each, or one (3, 3) pair).

    The angle comes from both the sine (the skew part of r1^T r2) and the cosine (its trace)
    by atan2. arccos of the trace alone loses small angles: rotations stored in float32, off
    the orthogonal by 6e-8, read 0.013 degrees apart (a median over a scene's cameras) when
    they were the same."""
    m = np.einsum("...ji,...jk->...ik", np.asarray(r1, float), np.asarray(r2, float))
    axial = np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    sine = 0.5 * np.linalg.norm(axial, axis=-1)
    cosine = 0.5 * (np.trace(m, axis1=-2, axis2=-1) - 1.0)
    return np.degrees(np.arctan2(sine, cosine))


def rotation_error_deg(r1: np.ndarray, r2: np.ndarray) -> float:
    """Degrees between two rotation matrices (`rotation_angles_deg`)."""
    return float(rotation_angles_deg(r1, r2))


def pose_errors(estimated, true) -> tuple[np.ndarray, np.ndarray]:
    """Per pair of camera-to-world 4x4 poses: the rotation between them in degrees and the
    distance between the camera centres (world units)."""
    a, b = np.asarray(estimated, float).reshape(-1, 4, 4), np.asarray(true, float).reshape(-1, 4, 4)
    return rotation_angles_deg(a[:, :3, :3], b[:, :3, :3]), np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)
