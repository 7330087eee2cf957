"""Dex-Net's antipodal grasp sampler on a depth image (gqcnn's AntipodalDepthImageGraspSampler,
with Dex-Net 4.0's parallel-jaw settings as defaults), and the contacts of an image grasp.

An image grasp is a centre (u, v) in pixels (u right, v down; pixel centres at +0.5), an angle
theta of the closing axis from the u axis towards v, and a depth: the z-depth along the optical
axis that the fingertips reach. The gripper approaches along the camera's optical axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import cv2
import numpy as np
from scipy import ndimage

from pipeline.cameras import Camera
from pipeline.engine.params import NonNegativeFloat, ParamError, PositiveFloat, Range


@dataclass
class SamplerConfig:
    friction: PositiveFloat = 1.0
    """Friction coefficient of the 2D friction-cone test (Dex-Net 4.0 PJ: 1.0)."""
    depth_grad_thresh: PositiveFloat = 0.0025
    """Depth step between neighbouring pixels of the downsampled image that makes an edge, metres."""
    depth_grad_sigma: Annotated[float, Range(0, 100)] = 1.0
    """Gaussian smoothing of the depth before edges and normals, pixels."""
    downsample: Annotated[int, Range(1, 64)] = 4
    """Edges are found on the depth image shrunk by this factor."""
    max_rejection_samples: Annotated[int, Range(1, 1_000_000)] = 4000
    """Antipodal pairs drawn at most."""
    min_dist_from_boundary: Annotated[int, Range(0, 8192)] = 45
    """Grasp centres at least this far from the image border, pixels."""
    min_depth_offset: NonNegativeFloat = 0.015
    """The fingertips go at least this far past the shallowest depth at the centre, metres."""
    max_depth_offset: NonNegativeFloat = 0.05
    """... and at most this far."""
    depth_samples_per_grasp: Annotated[int, Range(1, 100)] = 3
    """Grasp depths drawn per antipodal pair."""
    gripper_width: PositiveFloat = 0.05
    """Largest opening of the jaws, metres (YuMi: 50 mm)."""
    max_edge_pixels: Annotated[int, Range(1, 10_000)] = 3000
    """Edge pixels kept (at random) before pairing, to bound the pairwise test."""

    def check_params(self) -> None:
        if self.max_depth_offset < self.min_depth_offset:
            raise ParamError("max_depth_offset", f"expected at least min_depth_offset = {self.min_depth_offset:g}, "
                                               f"got {self.max_depth_offset:g}")


@dataclass
class ImageGrasps:
    """n image grasps: centre (n, 2) (u, v) pixels, angle (n,) radians, depth (n,) metres, and the
    edge pixels they came from, p1 and p2 (n, 2) (u, v)."""

    centre: np.ndarray
    angle: np.ndarray
    depth: np.ndarray
    p1: np.ndarray
    p2: np.ndarray

    def __len__(self) -> int:
        return len(self.angle)

    def axis(self) -> np.ndarray:
        """(n, 2) unit closing axes in the image, (du, dv)."""
        return np.stack([np.cos(self.angle), np.sin(self.angle)], 1)

    def take(self, idx: np.ndarray) -> "ImageGrasps":
        """The grasps at indices idx, in that order."""
        return ImageGrasps(self.centre[idx], self.angle[idx], self.depth[idx], self.p1[idx], self.p2[idx])

    @staticmethod
    def joined(parts: "list[ImageGrasps]") -> "ImageGrasps":
        """The grasps of every part, in order."""
        return ImageGrasps(*(np.concatenate([getattr(g, k) for g in parts])
                             for k in ("centre", "angle", "depth", "p1", "p2")))


def smoothed(depth: np.ndarray, sigma: float) -> np.ndarray:
    return ndimage.gaussian_filter(depth.astype(np.float64), sigma) if sigma > 0 else depth.astype(np.float64)


def depth_gradient(depth: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """(d/drow, d/dcol) of the depth smoothed by a Gaussian of `sigma` pixels: what edge normals
    and contact normals are taken from."""
    return tuple(np.gradient(smoothed(depth, sigma)))


def edge_pixels(depth_smooth: np.ndarray, cfg: SamplerConfig, mask: np.ndarray | None = None) -> np.ndarray:
    """(k, 2) (row, col) pixels where the smoothed depth jumps: its gradient, shrunk by
    `downsample`, above the threshold; scaled back to full size, inside `mask` if given."""
    h, w = depth_smooth.shape
    small = cv2.resize(depth_smooth.astype(np.float32),
                       (max(1, w // cfg.downsample), max(1, h // cfg.downsample)), interpolation=cv2.INTER_LINEAR)
    gy, gx = np.gradient(small)
    rows, cols = np.nonzero(np.hypot(gx, gy) > cfg.depth_grad_thresh)
    px = np.stack([rows, cols], 1) * cfg.downsample
    px = px[(px[:, 0] < h) & (px[:, 1] < w)]
    if mask is not None:
        px = px[mask[px[:, 0], px[:, 1]]]
    return px


def edge_normals(gradient: tuple[np.ndarray, np.ndarray], px: np.ndarray) -> np.ndarray:
    """(k, 2) unit (row, col) directions of increasing depth at pixels px, from the smoothed
    depth's gradient: out of the object, towards what lies behind it. (1, 0) where the gradient
    vanishes, as Dex-Net."""
    gy, gx = gradient
    n = np.stack([gy[px[:, 0], px[:, 1]], gx[px[:, 0], px[:, 1]]], 1)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(norm > 0, n / np.maximum(norm, 1e-12), np.array([1.0, 0.0]))


def antipodal_pairs(px: np.ndarray, normals: np.ndarray, friction: float, max_width_px: float) -> np.ndarray:
    """(m, 2) index pairs (i, j), i < j, of edge pixels whose normals face each other within the
    friction cone and that lie less than max_width_px apart."""
    cone = math.atan(friction)
    d = (px[None, :, :] - px[:, None, :]).astype(np.float64)
    dist = np.linalg.norm(d, axis=2)
    line = d / np.maximum(dist, 1e-12)[..., None]
    opposed = normals @ normals.T < -math.cos(cone)
    # Each normal within the cone about the contact line (either sense: Dex-Net takes |cos|).
    in_cone_i = np.abs(np.einsum("ik,ijk->ij", normals, line)) > math.cos(cone)
    in_cone_j = np.abs(np.einsum("jk,ijk->ij", normals, line)) > math.cos(cone)
    ok = opposed & in_cone_i & in_cone_j & (dist > 0) & (dist < max_width_px)
    i, j = np.nonzero(np.triu(ok, 1))
    return np.stack([i, j], 1)


def _depth_to_floor(camera: Camera, pixel: np.ndarray, floor: float) -> float:
    """The z-depth at which the ray of pixel (row, col) comes down to world height `floor`
    (infinite if it never does)."""
    uv = np.array([[pixel[1] + 0.5, pixel[0] + 0.5]])
    origin = camera.c2w[2, 3]
    fall = origin - deproject(camera, uv, np.ones(1))[0, 2]  # height lost per metre of z-depth
    return (origin - floor) / fall if fall > 0 else math.inf


def deproject(camera: Camera, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(n, 3) world points of pixels uv (n, 2) (continuous, pixel centres at +0.5) at z-depths z (n,)."""
    cam = np.stack([(uv[:, 0] - camera.cx) / camera.fx * z, -(uv[:, 1] - camera.cy) / camera.fy * z, -z], 1)
    return cam @ camera.c2w[:3, :3].T + camera.c2w[:3, 3]


def image_directions_to_world(camera: Camera, d: np.ndarray) -> np.ndarray:
    """(n, 3) world directions in the image plane of image directions d (n, 2) (du, dv; v down)."""
    return np.stack([d[:, 0], -d[:, 1], np.zeros(len(d))], 1) @ camera.c2w[:3, :3].T


def sample_antipodal(depth: np.ndarray, camera: Camera, cfg: SamplerConfig, n: int, rng: np.random.Generator,
                     mask: np.ndarray | None = None, obstacles: np.ndarray | None = None,
                     floor: float | None = None) -> ImageGrasps:
    """Up to n image grasps from antipodal edge pairs of an inpainted depth image (h, w).
    `floor`, if given, is the world height the fingertips must stay above (the table's, plus the
    collision check's clearance). Dex-Net draws the fingertips' depth 15-50 mm past the top at
    the centre, which on an object under about 2 cm puts every draw into the table; with a floor
    the draws stop there, and on a short object they start half-way from its top to the floor.
    `obstacles`, if given, is a depth image of the same camera (NaN where empty) of surfaces that
    are never grasped but stand in the way: the grasp depth is measured from the shallowest of
    them and `depth` at the centre, as the gripper comes down on both (a pawn's head, taken out
    of `depth` as a speckle, would otherwise leave an inpainted hole there, and every grasp
    depth below the table)."""
    h, w = depth.shape
    ds = smoothed(depth, cfg.depth_grad_sigma)
    px = edge_pixels(ds, cfg, mask)
    if len(px) > cfg.max_edge_pixels:
        px = px[rng.choice(len(px), cfg.max_edge_pixels, replace=False)]
    normals = edge_normals(np.gradient(ds), px)
    valid = depth[mask] if mask is not None and mask.any() else depth
    nearest = float(np.nanmin(valid)) + cfg.min_depth_offset
    max_width_px = cfg.gripper_width * camera.fx / nearest
    pairs = antipodal_pairs(px, normals, cfg.friction, max_width_px)
    empty = ImageGrasps(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)))
    if len(pairs) == 0:
        return empty
    order = rng.permutation(len(pairs))[:cfg.max_rejection_samples]
    out = {"centre": [], "angle": [], "depth": [], "p1": [], "p2": []}
    margin = cfg.min_dist_from_boundary
    for k in order:
        a, b = px[pairs[k, 0]], px[pairs[k, 1]]  # (row, col)
        centre = (a + b) // 2
        if not (margin <= centre[0] < h - margin and margin <= centre[1] < w - margin):
            continue
        axis = (b - a).astype(np.float64)
        angle = math.pi / 2 if axis[1] == 0 else math.atan2(axis[0], axis[1])
        uv = np.array([[a[1] + 0.5, a[0] + 0.5], [b[1] + 0.5, b[0] + 0.5]])
        ends = deproject(camera, uv, np.array([depth[a[0], a[1]], depth[b[0], b[1]]]))
        if np.linalg.norm(ends[1] - ends[0]) > cfg.gripper_width:
            continue
        rows, cols = slice(max(centre[0] - 1, 0), centre[0] + 1), slice(max(centre[1] - 1, 0), centre[1] + 1)
        top = float(np.min(depth[rows, cols]))
        if obstacles is not None:
            top = float(np.fmin(top, np.nanmin(obstacles[rows, cols], initial=np.inf)))
        if not np.isfinite(top) or top <= 0:
            continue
        lo, hi = cfg.min_depth_offset, cfg.max_depth_offset
        if floor is not None:
            room = _depth_to_floor(camera, centre, floor) - top  # how far past the top the tips may go
            if room <= 0:
                continue
            lo, hi = min(lo, room / 2), min(hi, room)
        for z in rng.uniform(top + lo, top + hi, cfg.depth_samples_per_grasp):
            out["centre"].append((centre[1] + 0.5, centre[0] + 0.5))
            out["angle"].append(angle)
            out["depth"].append(z)
            out["p1"].append(uv[0])
            out["p2"].append(uv[1])
        if len(out["angle"]) >= n:
            break
    if not out["angle"]:
        return empty
    return ImageGrasps(*(np.asarray(out[k], np.float64)[:n] for k in ("centre", "angle", "depth", "p1", "p2")))


@dataclass
class Contacts:
    """Where the closing jaws of n image grasps meet the surface at the grasp depth: world points
    p1, p2 (n, 3), inward unit normals n1, n2 (n, 3), and `found` (n,): both jaws start in free
    space and meet something."""

    p1: np.ndarray
    p2: np.ndarray
    n1: np.ndarray
    n2: np.ndarray
    found: np.ndarray


def jaw_contacts(depth: np.ndarray, camera: Camera, grasps: ImageGrasps, gripper_width: float,
                 sigma: float = 1.0, steps: int = 96,
                 gradient: tuple[np.ndarray, np.ndarray] | None = None) -> Contacts:
    """Close each grasp's jaws from its full opening along the image axis at the grasp depth; a
    jaw stops at the first pixel whose surface is nearer the camera than the grasp depth. The
    contact normal is the image gradient of the depth smoothed by `sigma` there, turned into the
    image plane (`gradient`: that gradient, from depth_gradient, when the caller already has it)."""
    h, w = depth.shape
    n = len(grasps)
    gy, gx = gradient if gradient is not None else depth_gradient(depth, sigma)
    half_px = gripper_width / 2 * camera.fx / grasps.depth  # (n,)
    axis = grasps.axis()
    t = np.linspace(-1.0, 1.0, steps)[None, :] * half_px[:, None]  # (n, steps), jaw 1 at -1
    uv = grasps.centre[:, None, :] + t[..., None] * axis[:, None, :]
    cols = np.clip(np.floor(uv[..., 0]).astype(int), 0, w - 1)
    rows = np.clip(np.floor(uv[..., 1]).astype(int), 0, h - 1)
    inside = depth[rows, cols] < grasps.depth[:, None]  # the object is in the way at the grasp depth
    # A jaw that starts inside a surface (the grasp depth is below the table, or the opening
    # is too small for what is there) has no contact to close onto.
    found = inside.any(1) & ~inside[:, 0] & ~inside[:, -1]
    first = np.argmax(inside, 1)  # jaw 1 comes from t = -1
    last = steps - 1 - np.argmax(inside[:, ::-1], 1)  # jaw 2 from t = +1
    idx = np.arange(n)
    points, normals = [], []
    for k, sign in ((first, -1.0), (last, 1.0)):
        p = deproject(camera, uv[idx, k], grasps.depth)
        g = np.stack([gx[rows[idx, k], cols[idx, k]], gy[rows[idx, k], cols[idx, k]]], 1)  # (du, dv)
        norm = np.linalg.norm(g, axis=1, keepdims=True)
        # Fall back to the closing axis where the depth is flat (grazing or inside the object).
        outward = np.where(norm > 1e-9, g / np.maximum(norm, 1e-12), sign * axis)
        points.append(p)
        normals.append(-image_directions_to_world(camera, outward))  # inward: into the object
    return Contacts(points[0], points[1], normals[0], normals[1], found)
