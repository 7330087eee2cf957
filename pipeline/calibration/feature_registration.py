"""Views the board cannot place, placed by the rest of the image: SIFT features of such a view
matched to the views whose poses are known, those features' 3D points triangulated from pairs
of the known views, and the view's pose found by RANSAC PnP on the 2D-3D matches. The pose is
good to a few tenths of a degree, which the NeRF's own pose refinement then takes further.
Everything here is in OpenCV's conventions (world-to-camera, pixel centres at integers).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.calibration.bundle import Intrinsics

RATIO = 0.8
"""Lowe's ratio test on the two nearest descriptors."""
NEIGHBOURS = 6
"""How many known views, those sharing the most matches with a view, its points come from."""
TRIANGULATION_PX = 1.5
"""A triangulated point must reproject this close in both views it came from."""
MIN_PARALLAX_DEG = 2.0
"""...and be seen from directions at least this far apart."""
PNP_PX = 2.0
"""RANSAC PnP's inlier threshold, pixels."""
EPIPOLAR_PX = 2.0
"""How far from its epipolar line a feature's match may lie, pixels (the known poses are good to
a few tenths of a degree)."""
GUESS_EPIPOLAR_PX = 6.0
"""The same for a view's own matches when only a rough guess of its pose guides them."""
GUIDED_VIEWS = 12
"""A guided view is matched to this many known views, those whose cameras are nearest its guess
(farther ones share little of what it sees)."""


@dataclass
class Features:
    points: np.ndarray
    """(n, 2) keypoint positions, pixel centres at integers."""
    descriptors: np.ndarray
    """(n, 128) RootSIFT descriptors, float32."""


@dataclass
class Registration:
    w2c: np.ndarray
    inliers: int
    matches: int
    rms_px: float
    views: list[int]
    """The known views its points were triangulated from."""


def features(gray: np.ndarray, n: int = 4000) -> Features:
    """SIFT keypoints and RootSIFT descriptors (L1-normalised, square-rooted: Euclidean distance
    then compares as the Hellinger kernel, which matches better)."""
    sift = cv2.SIFT_create(nfeatures=n, contrastThreshold=0.02)
    keypoints, desc = sift.detectAndCompute(gray, None)
    if desc is None:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32))
    desc = np.sqrt(desc / (desc.sum(1, keepdims=True) + 1e-9)).astype(np.float32)
    return Features(np.array([k.pt for k in keypoints], np.float64), desc)


def match(a: Features, b: Features) -> np.ndarray:
    """(m, 2) indices (into a, into b) of mutual nearest neighbours that pass the ratio test."""
    if len(a.points) < 2 or len(b.points) < 2:
        return np.zeros((0, 2), int)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    fwd = [m for m, n in matcher.knnMatch(a.descriptors, b.descriptors, k=2) if m.distance < RATIO * n.distance]
    back = {m.queryIdx: m.trainIdx for m, n in matcher.knnMatch(b.descriptors, a.descriptors, k=2)
            if m.distance < RATIO * n.distance}
    return np.array([(m.queryIdx, m.trainIdx) for m in fwd if back.get(m.trainIdx) == m.queryIdx], int).reshape(-1, 2)


def _centre(w2c: np.ndarray) -> np.ndarray:
    return -w2c[:3, :3].T @ w2c[:3, 3]


def _project(w2c: np.ndarray, intr: Intrinsics, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of world points x (n, 3) and their depths."""
    cam = x @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    uv = cam[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None]
    return np.stack([intr.fx * uv[:, 0] + intr.cx, intr.fy * uv[:, 1] + intr.cy], 1), z


def _fundamental(wa: np.ndarray, wb: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """F with x_b^T F x_a = 0 for the known poses of two views."""
    rel = wb @ np.linalg.inv(wa)
    t = rel[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    k_inv = np.linalg.inv(intr.K)
    return k_inv.T @ tx @ rel[:3, :3] @ k_inv


def _near_lines(lines: np.ndarray, points: np.ndarray, tolerance_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(line index, point index) of every homogeneous point within tolerance_px of a normalised
    line, found in blocks of lines: a view's thousands of features by another's make arrays of
    tens of MB that are slow to make whole."""
    rows, cols = [], []
    for start in range(0, len(lines), 256):
        r, c = np.nonzero(np.abs(lines[start:start + 256] @ points.T) < tolerance_px)
        rows.append(r + start)
        cols.append(c)
    return np.concatenate(rows), np.concatenate(cols)


def guided_matches(fa: Features, fb: Features, wa: np.ndarray, wb: np.ndarray, intr: Intrinsics,
                   which: np.ndarray, tolerance_px: float = None) -> np.ndarray:
    """(m, 2) matches (into a, into b) of the features `which` of view a, each searched for only
    within `tolerance_px` (default EPIPOLAR_PX) of its epipolar line in view b: the known poses
    rule out the look-alikes of a repeated texture that an unguided ratio test gives up on."""
    tolerance_px = EPIPOLAR_PX if tolerance_px is None else tolerance_px
    if len(which) == 0 or len(fb.points) < 2:
        return np.zeros((0, 2), int)
    f = _fundamental(wa, wb, intr)
    xa = np.c_[fa.points[which], np.ones(len(which))]
    lines = xa @ f.T  # (n, 3) lines in b
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True) + 1e-12
    xb = np.c_[fb.points, np.ones(len(fb.points))]
    rows, cols = _near_lines(lines, xb, tolerance_px)
    if len(rows) == 0:
        return np.zeros((0, 2), int)
    dot = np.einsum("ij,ij->i", fa.descriptors[which[rows]], fb.descriptors[cols])  # a few % of all pairs
    dist = np.sqrt(np.maximum(2.0 - 2.0 * dot, 0.0))  # unit descriptors
    # Each feature's nearest candidate and the next: sorted by feature, then by distance.
    order = np.lexsort((dist, rows))
    rows, cols, dist = rows[order], cols[order], dist[order]
    first = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    after = np.minimum(first + 1, len(rows) - 1)
    second = np.where((first + 1 < len(rows)) & (rows[after] == rows[first]), dist[after], np.inf)
    ok = dist[first] < RATIO * second
    return np.stack([which[rows[first[ok]]], cols[first[ok]]], 1)


def triangulated(fa: Features, fb: Features, wa: np.ndarray, wb: np.ndarray, intr: Intrinsics,
                 which: np.ndarray) -> dict[int, np.ndarray]:
    """{feature index in a: world point} for the features `which` of view a matched in view b
    (guided_matches) that triangulate consistently (TRIANGULATION_PX, MIN_PARALLAX_DEG, in
    front of both)."""
    m = guided_matches(fa, fb, wa, wb, intr, which)
    if len(m) == 0:
        return {}
    k = intr.K
    xa, xb = fa.points[m[:, 0]], fb.points[m[:, 1]]
    h = cv2.triangulatePoints(k @ wa[:3], k @ wb[:3], xa.T, xb.T)
    x = (h[:3] / np.where(np.abs(h[3]) < 1e-12, 1e-12, h[3])).T
    pa, za = _project(wa, intr, x)
    pb, zb = _project(wb, intr, x)
    ra, rb = x - _centre(wa), x - _centre(wb)
    cos = (ra * rb).sum(1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1) + 1e-12)
    good = ((za > 0) & (zb > 0) & (np.linalg.norm(pa - xa, axis=1) < TRIANGULATION_PX)
            & (np.linalg.norm(pb - xb, axis=1) < TRIANGULATION_PX) & (cos < np.cos(np.radians(MIN_PARALLAX_DEG))))
    return {int(i): p for i, p, g in zip(m[:, 0], x, good) if g}


def register(view: Features, known: dict[int, tuple[Features, np.ndarray]], intr: Intrinsics,
             guesses: list[np.ndarray] = (), min_inliers: int = 30) -> Registration | None:
    """The pose of a view with features `view`, from the known views `known` ({index: (features,
    world-to-camera)}); None when fewer than `min_inliers` matches agree on one. Each of
    `guesses` (rough world-to-camera poses, such as one marker's two planar-PnP solutions) guides
    the view's matching along epipolar lines (GUESS_EPIPOLAR_PX); without guesses it is
    unguided. The guess whose pose gathers the most inliers wins."""
    best = None
    for guess in list(guesses) or [None]:
        if guess is None:
            pairs = {j: match(view, f) for j, (f, _) in known.items()}
        else:
            every = np.arange(len(view.points))
            pairs = {j: guided_matches(view, known[j][0], guess, known[j][1], intr, every, GUESS_EPIPOLAR_PX)
                     for j in _nearest_views(guess, known, GUIDED_VIEWS)}
        found = _pose_from_pairs(view, known, intr, pairs, min_inliers)
        if found is not None and (best is None or found.inliers > best.inliers):
            best = found
    return best


def _nearest_views(w2c: np.ndarray, known: dict, count: int) -> list[int]:
    """The `count` known views whose camera centres lie nearest that of the pose w2c."""
    centre = _centre(w2c)
    return sorted(known, key=lambda j: float(np.linalg.norm(_centre(known[j][1]) - centre)))[:count]


def _pose_from_pairs(view: Features, known, intr: Intrinsics, pairs: dict[int, np.ndarray],
                     min_inliers: int) -> Registration | None:
    near = sorted(pairs, key=lambda j: -len(pairs[j]))[:NEIGHBOURS]
    near = [j for j in near if len(pairs[j]) > 0]
    obj, img = {}, {}
    for j in near:
        fj, wj = known[j]
        to_view = {int(q): int(p) for p, q in pairs[j]}  # feature in j -> feature in view
        which = np.array(sorted(q for q, p in to_view.items() if p not in obj), int)
        for k in near:
            if k == j or len(which) == 0:
                continue
            fk, wk = known[k]
            for q, x in triangulated(fj, fk, wj, wk, intr, which).items():
                p = to_view[q]
                if p not in obj:
                    obj[p], img[p] = x, view.points[p]
            which = np.array([q for q in which if to_view[int(q)] not in obj], int)
    if len(obj) < min_inliers:
        return None
    keys = sorted(obj)
    world = np.array([obj[p] for p in keys], np.float64)
    pixels = np.array([img[p] for p in keys], np.float64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(world, pixels, intr.K, None, reprojectionError=PNP_PX,
                                             iterationsCount=2000, confidence=0.9999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    inl = inl[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(world[inl], pixels[inl], intr.K, None, rvec, tvec)
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    proj, z = _project(w2c, intr, world)
    err = np.linalg.norm(proj - pixels, axis=1)
    final = (err < PNP_PX) & (z > 0)
    if final.sum() < min_inliers:
        return None
    return Registration(w2c, int(final.sum()), len(world), float(np.sqrt((err[final] ** 2).mean())), near)
