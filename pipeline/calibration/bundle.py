"""Bundle adjustment of camera poses (and optionally shared intrinsics) against board corners
whose world positions are known, with a robust loss and a sparse Jacobian
(scipy.optimize.least_squares). Everything here is in OpenCV's conventions: world-to-camera
poses, camera looking down +z, pixel centres at integers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from pipeline.calibration.markers import Detection

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2")


@dataclass
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        return np.array([self.k1, self.k2, 0.0, 0.0])

    def as_dict(self) -> dict[str, float]:
        return {n: float(getattr(self, n)) for n in INTRINSIC_NAMES}


def project(world: np.ndarray, rotation: np.ndarray, translation: np.ndarray, intr: np.ndarray) -> np.ndarray:
    """Pixels of (n, 3) world points seen by cameras with per-point (n, 3, 3) world-to-camera
    rotations and (n, 3) translations; `intr` is (fx, fy, cx, cy, k1, k2)."""
    cam = np.einsum("nij,nj->ni", rotation, world) + translation
    x = cam[:, :2] / cam[:, 2:3]
    r2 = (x ** 2).sum(1, keepdims=True)
    x = x * (1 + intr[4] * r2 + intr[5] * r2 ** 2)
    return np.stack([intr[0] * x[:, 0] + intr[2], intr[1] * x[:, 1] + intr[3]], 1)


def initial_pose(det: Detection, intr: Intrinsics, inlier_px: float = 4.0) -> np.ndarray | None:
    """World-to-camera pose from the board's corners, robust to markers seen through glass.

    Each marker alone gives a pose hypothesis (PnP on its 4 corners, both IPPE solutions); the
    one that the most markers agree with (all 4 corners within `inlier_px`) wins and is refined
    on those markers. None if no hypothesis has a positive depth and two agreeing markers
    (or the only one there is).
    """
    n_markers = len(det.image_points) // 4
    best, best_inliers = None, None
    for m in range(n_markers):
        sl = slice(4 * m, 4 * m + 4)
        n_sol, rvecs, tvecs, _ = cv2.solvePnPGeneric(det.world_points[sl], det.image_points[sl], intr.K, intr.dist,
                                                      flags=cv2.SOLVEPNP_IPPE)
        for rvec, tvec in zip(rvecs[:n_sol], tvecs[:n_sol]):
            if tvec[2, 0] <= 0:
                continue
            proj, _ = cv2.projectPoints(det.world_points, rvec, tvec, intr.K, intr.dist)
            err = np.linalg.norm(proj.reshape(-1, 2) - det.image_points, axis=1).reshape(-1, 4).max(1)
            inliers = err < inlier_px
            if best_inliers is None or inliers.sum() > best_inliers.sum():
                best, best_inliers = (rvec, tvec), inliers
    if best is None or best_inliers.sum() < min(2, n_markers):
        return None
    idx = np.repeat(best_inliers, 4)
    ok, rvec, tvec = cv2.solvePnP(det.world_points[idx], det.image_points[idx], intr.K, intr.dist, best[0].copy(),
                                  best[1].copy(), useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or tvec[2, 0] <= 0 or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return None
    m = np.eye(4)
    m[:3, :3] = cv2.Rodrigues(rvec)[0]
    m[:3, 3] = tvec.ravel()
    return m


@dataclass
class BundleResult:
    intrinsics: Intrinsics
    poses: list[np.ndarray]
    """World-to-camera 4x4, one per view."""
    residuals: list[np.ndarray]
    """Per view, (n_i, 2) reprojection residuals (pixels) of all its corners."""
    inliers: list[np.ndarray]
    """Per view, which corners the final solve used."""
    cost_history: list[float] = field(default_factory=list)

    def rms(self, view: int) -> float:
        r = self.residuals[view][self.inliers[view]]
        return float(np.sqrt((r ** 2).sum(1).mean())) if len(r) else float("nan")

    def overall_rms(self) -> float:
        r = np.concatenate([res[inl] for res, inl in zip(self.residuals, self.inliers)])
        return float(np.sqrt((r ** 2).sum(1).mean()))


class BundleProblem:
    """Reprojection residuals of all corners and their analytic Jacobian.

    Parameters x: the free intrinsics (those named in `refine`), then per view (delta, t): the
    rotation is exp(delta) times the initial one, so the Jacobian is exact at delta = 0 and
    close to it near there (the residuals are always exact).
    """

    def __init__(self, views: list[Detection], poses: list[np.ndarray], intr: Intrinsics, refine: tuple[str, ...]):
        self.refine = tuple(refine)
        self.free = [INTRINSIC_NAMES.index(n) for n in refine]
        self.base = np.array([getattr(intr, n) for n in INTRINSIC_NAMES], dtype=np.float64)
        self.world = np.concatenate([v.world_points for v in views])
        self.pixels = np.concatenate([v.image_points for v in views])
        self.view_of = np.concatenate([np.full(len(v.world_points), i) for i, v in enumerate(views)])
        self.n_views = len(views)
        self.rot0 = np.array([p[:3, :3] for p in poses])
        self.trans0 = np.array([p[:3, 3] for p in poses])

    def x0(self) -> np.ndarray:
        nf = len(self.free)
        x = np.concatenate([self.base[self.free], np.zeros(6 * self.n_views)])
        x[nf:].reshape(self.n_views, 6)[:, 3:] = self.trans0
        return x

    def unpack(self, x):
        nf = len(self.free)
        intr_v = self.base.copy()
        intr_v[self.free] = x[:nf]
        ext = x[nf:].reshape(self.n_views, 6)
        return intr_v, Rotation.from_rotvec(ext[:, :3]).as_matrix() @ self.rot0, ext[:, 3:]

    def residuals(self, x, mask):
        intr_v, rot, trans = self.unpack(x)
        v = self.view_of[mask]
        return (project(self.world[mask], rot[v], trans[v], intr_v) - self.pixels[mask]).ravel()

    def jacobian(self, x, mask):
        nf = len(self.free)
        intr_v, rot, trans = self.unpack(x)
        v = self.view_of[mask]
        rw = np.einsum("nij,nj->ni", rot[v], self.world[mask])
        pc = rw + trans[v]
        z = pc[:, 2]
        xn, yn = pc[:, 0] / z, pc[:, 1] / z
        fx, fy, _cx, _cy, k1, k2 = intr_v
        r2 = xn * xn + yn * yn
        d = 1 + k1 * r2 + k2 * r2 * r2
        dd = 2 * (k1 + 2 * k2 * r2)  # d(d)/d(r2) * 2
        du_dx, du_dy = fx * (d + xn * dd * xn), fx * xn * dd * yn
        dv_dx, dv_dy = fy * yn * dd * xn, fy * (d + yn * dd * yn)
        m = len(z)
        zero, one = np.zeros(m), np.ones(m)
        dxn = np.stack([1 / z, zero, -xn / z], 1)
        dyn = np.stack([zero, 1 / z, -yn / z], 1)
        du_dpc = du_dx[:, None] * dxn + du_dy[:, None] * dyn
        dv_dpc = dv_dx[:, None] * dxn + dv_dy[:, None] * dyn
        # d(pc)/d(delta) = -[R X]x (left perturbation), d(pc)/d(t) = I
        skew = np.zeros((m, 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -rw[:, 2], rw[:, 1], -rw[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = rw[:, 2], -rw[:, 1], rw[:, 0]
        du_drot = -np.einsum("ni,nij->nj", du_dpc, skew)
        dv_drot = -np.einsum("ni,nij->nj", dv_dpc, skew)
        jac = np.zeros((2 * m, len(x)))
        rows_u, rows_v = np.arange(0, 2 * m, 2), np.arange(1, 2 * m, 2)
        cols = nf + 6 * v
        for k in range(3):
            jac[rows_u, cols + k], jac[rows_v, cols + k] = du_drot[:, k], dv_drot[:, k]
            jac[rows_u, cols + 3 + k], jac[rows_v, cols + 3 + k] = du_dpc[:, k], dv_dpc[:, k]
        intr_jac = {"fx": (xn * d, zero), "fy": (zero, yn * d), "cx": (one, zero), "cy": (zero, one),
                    "k1": (fx * xn * r2, fy * yn * r2), "k2": (fx * xn * r2 * r2, fy * yn * r2 * r2)}
        for col, name in enumerate(self.refine):
            jac[rows_u, col], jac[rows_v, col] = intr_jac[name]
        return jac


def adjust(views: list[Detection], poses: list[np.ndarray], intr: Intrinsics, refine: tuple[str, ...] = (),
           loss: str = "huber", f_scale: float = 0.5, outlier_px: float = 1.0) -> BundleResult:
    """Jointly refine every view's pose and the intrinsics named in `refine`.

    After each robust solve, a marker any of whose corners reprojects more than `outlier_px`
    off (a marker seen through glass is displaced as a whole; so is a misdetection) is dropped,
    and the problem is solved again.
    """
    prob = BundleProblem(views, poses, intr, refine)
    everything = np.ones(len(prob.world), bool)
    inliers = everything.copy()
    history = []
    x = prob.x0()
    for _round in range(4):
        sol = least_squares(prob.residuals, x, jac=prob.jacobian, loss=loss, f_scale=f_scale, x_scale="jac",
                            method="trf", tr_solver="exact", args=(inliers,), max_nfev=500,
                            ftol=1e-12, xtol=1e-12, gtol=1e-10)
        x = sol.x
        history.append(float(sol.cost))
        bad_corner = np.linalg.norm(prob.residuals(x, everything).reshape(-1, 2), axis=1) >= outlier_px
        # Corners come in fours, one marker each: drop whole markers.
        keep = ~np.repeat(bad_corner.reshape(-1, 4).any(1), 4)
        if np.array_equal(keep, inliers):
            break
        inliers = keep
    intr_v, rot, trans = prob.unpack(x)
    all_res = prob.residuals(x, everything).reshape(-1, 2)
    out_poses = []
    for i in range(prob.n_views):
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rot[i], trans[i]
        out_poses.append(m)
    view_of = prob.view_of
    return BundleResult(Intrinsics(*intr_v), out_poses, [all_res[view_of == i] for i in range(prob.n_views)],
                        [inliers[view_of == i] for i in range(prob.n_views)], history)
