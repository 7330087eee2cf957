"""Density in front of the cameras: the mark of a NeRF that has painted one view's details into
the space close to that camera ("floaters"), which its training images do not show.

A training camera sees the scene from some distance; a surface much nearer to it than that
distance, seen by few of the other cameras, is most often a floater. Measured on the training's
occupancy density grid (the field's density, max-sampled per cell), with no network evaluated:
for each training camera, rays on a coarse pixel grid are marched from the camera to a fraction
of its distance to the box's centre, and a ray counts as blocked where it meets a cell denser
than m (the depth threshold) on the way. Needs only numpy.
"""

from __future__ import annotations

import numpy as np

from pipeline.cameras import pixel_directions

NEAR_FRACTION = 0.5
"""Rays are marched to this fraction of each camera's distance to the box's centre: a real
surface that near would fill the view of a tabletop capture, so it is found in few views."""


def blocked_near_cameras(density: np.ndarray, box: np.ndarray, c2w: np.ndarray, intrinsics: np.ndarray,
                         width: int, height: int, threshold: float, near_fraction: float = NEAR_FRACTION,
                         grid: tuple[int, int] = (32, 24)) -> np.ndarray:
    """Per camera, the fraction of its rays (a `grid` of pixels across the image) that meet a
    cell of `density` (gx, gy, gz) over `box` [[min], [max]] above `threshold` (per world unit)
    within `near_fraction` of the camera's distance to the box's centre. c2w (n, 4, 4),
    intrinsics (n, 4) fx fy cx cy of images `width` x `height` pixels."""
    box = np.asarray(box, np.float64)
    dims = np.array(density.shape)
    cell = (box[1] - box[0]) / dims
    step = 0.5 * float(cell.min())
    dense = density > threshold
    gx, gy = grid
    out = np.zeros(len(c2w))
    centre = box.mean(axis=0)
    for i, (pose, (fx, fy, cx, cy)) in enumerate(zip(np.asarray(c2w, np.float64), np.asarray(intrinsics, np.float64))):
        # A pixel grid scaled to the image: the same directions pixel_directions gives its pixels.
        sx, sy = gx / width, gy / height
        d = pixel_directions(gx, gy, fx * sx, fy * sy, cx * sx, cy * sy).reshape(-1, 3) @ pose[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = pose[:3, 3]
        reach = near_fraction * float(np.linalg.norm(o - centre))
        t = np.arange(step * 0.5, reach, step)
        if t.size == 0:
            continue
        p = o[None, None, :] + t[None, :, None] * d[:, None, :]  # (rays, steps, 3)
        u = (p - box[0]) / (box[1] - box[0])
        inside = np.all((u >= 0) & (u < 1), axis=2)
        idx = np.clip(np.floor(u * dims).astype(np.int64), 0, dims - 1)
        hit = inside & dense[idx[..., 0], idx[..., 1], idx[..., 2]]
        out[i] = float(hit.any(axis=1).mean())
    return out
