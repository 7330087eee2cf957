"""Pinhole cameras in the project's one convention, and the one helper that converts to OpenCV.

Convention (that of NeRF/Blender, instant-ngp and nerfstudio's transforms.json):
  - `c2w` is camera-to-world, 4x4, with OpenGL axes: x right, y up, looking down -z;
  - pixel (col, row) covers [col, col+1) x [row, row+1), so its centre is at (col + 0.5, row + 0.5);
    a centred principal point is (w / 2, h / 2).
OpenCV looks down +z with y down and puts pixel centres at integers; `to_opencv` converts both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
ROTATION_TOLERANCE = 1e-3
"""|R^T R - I| and |last row - [0, 0, 0, 1]| allowed in a pose: poses written with 6 decimals
are off by about 1e-6; a scaled or sheared matrix by far more."""


def rigid_problem(m, tol: float = ROTATION_TOLERANCE) -> str | None:
    """Why a matrix is not a rigid 4x4 transform (finite, last row [0, 0, 0, 1], an orthonormal
    rotation of determinant +1), or None."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4):
        return f"has shape {list(m.shape)}; expected 4x4"
    if not np.all(np.isfinite(m)):
        return "holds NaN or infinite entries"
    if np.abs(m[3] - [0, 0, 0, 1]).max() > tol:
        return f"last row is {m[3].tolist()}; expected [0, 0, 0, 1]"
    r = m[:3, :3]
    off = float(np.abs(r.T @ r - np.eye(3)).max())
    if off > tol:
        return f"rotation is not orthonormal (R^T R off by {off:.2g}; scaled or sheared?)"
    if np.linalg.det(r) < 0:
        return "rotation is a reflection (determinant -1)"
    return None


@dataclass
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    c2w: np.ndarray
    """(4, 4) camera-to-world, OpenGL axes."""

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @property
    def position(self) -> np.ndarray:
        return self.c2w[:3, 3].copy()

    @property
    def forward(self) -> np.ndarray:
        return -self.c2w[:3, 2]

    def with_pose(self, c2w: np.ndarray) -> "Camera":
        return Camera(self.width, self.height, self.fx, self.fy, self.cx, self.cy, np.asarray(c2w, dtype=np.float64))

    def to_json(self) -> dict:
        return {"w": self.width, "h": self.height, "fl_x": self.fx, "fl_y": self.fy, "cx": self.cx, "cy": self.cy,
                "camera_angle_x": 2 * math.atan(self.width / (2 * self.fx)),
                "transform_matrix": np.asarray(self.c2w).tolist()}

    @staticmethod
    def from_json(d: dict) -> "Camera":
        return Camera(int(d["w"]), int(d["h"]), float(d["fl_x"]), float(d["fl_y"]), float(d["cx"]), float(d["cy"]),
                      np.array(d["transform_matrix"], dtype=np.float64))

    def to_opencv(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, world-to-camera 4x4) in OpenCV's conventions (pixel centres at integers)."""
        K = self.K.copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        w2c = np.linalg.inv(self.c2w @ OPENGL_TO_OPENCV)
        return K, w2c

    @staticmethod
    def from_opencv(width: int, height: int, K: np.ndarray, w2c: np.ndarray) -> "Camera":
        c2w = np.linalg.inv(w2c) @ OPENGL_TO_OPENCV
        return Camera(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5, c2w)


def pixel_directions(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(height, width, 3) camera-frame directions through the pixel centres, OpenGL axes,
    z = -1 (not normalised: a z-depth times this is the camera-frame point)."""
    rows, cols = np.mgrid[0:height, 0:width]
    return np.stack([(cols + 0.5 - cx) / fx, -(rows + 0.5 - cy) / fy, -np.ones((height, width))], -1)


def intrinsics_from_fov(width: int, height: int, fov_x_deg: float) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) for a horizontal field of view, square pixels, centred principal point."""
    fx = width / (2.0 * math.tan(math.radians(fov_x_deg) / 2.0))
    return fx, fx, width / 2.0, height / 2.0


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world (OpenGL axes) for a camera at `eye` looking at `target`.

    When the view is along `up` (a camera straight above the table), world +y is image up.
    """
    eye = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - eye
    f /= np.linalg.norm(f)
    up = np.asarray(up, dtype=np.float64)
    if abs(np.dot(f, up) / np.linalg.norm(up)) > 0.999:
        up = np.array([0.0, 1.0, 0.0]) if abs(f[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, -f, eye
    return c2w


def phoxi_s(height_m: float = 0.7) -> Camera:
    """Dex-Net 4.0's PhoXi S (516 x 386, fx = fy = 552.5, cx = 255.5, cy = 191.75 in OpenCV's
    integer-centre convention), looking straight down at the table centre from `height_m`."""
    return Camera(516, 386, 552.5, 552.5, 255.5 + 0.5, 191.75 + 0.5, look_at((0, 0, height_m), (0, 0, 0)))
