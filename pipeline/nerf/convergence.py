"""Whether a training's threshold depth has stopped changing: the early-stop signal (Evo-NeRF
stops capture and training once the geometry a grasp needs has settled).

Every check renders the threshold depth of a camera looking straight down at the scene box's
centre, from high enough for the box's floor to fill its view (the PhoXi S's field of view, at
half its resolution), and compares it with the previous check's: the share of pixels whose
depth moved by more than `tolerance` (or appeared or vanished). Needs only numpy and taichi.
"""

from __future__ import annotations

import numpy as np

from pipeline.cameras import Camera, look_at

WIDTH, HEIGHT, FOCAL = 258, 193, 276.25
"""Half the PhoXi S's 516 x 386 pixels at its focal length (50 degrees across)."""


def overhead_camera(box: np.ndarray) -> Camera:
    """A camera above the box's centre, looking down, seeing the whole of the box's floor."""
    box = np.asarray(box, np.float64)
    centre = box.mean(axis=0)
    ex, ey = box[1][0] - box[0][0], box[1][1] - box[0][1]
    # Far enough for both of the floor's sides to fit the image's width and height.
    height = float(max(ex / WIDTH, ey / HEIGHT)) * FOCAL
    eye = np.array([centre[0], centre[1], box[0][2] + height])
    return Camera(WIDTH, HEIGHT, FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2, look_at(eye, (centre[0], centre[1], box[0][2])))


def changed_share(before: np.ndarray, after: np.ndarray, tolerance: float) -> float:
    """Share of the pixels with a depth in either map whose depth moved by more than
    `tolerance`, appeared or vanished."""
    a, b = np.isfinite(before), np.isfinite(after)
    either = a | b
    if not either.any():
        return 0.0
    moved = (a != b) | (a & b & (np.abs(np.where(a & b, after - before, 0.0)) > tolerance))
    return float(moved[either].mean())


class DepthConvergence:
    """Threshold depth of the overhead camera at successive checks, and how much it changed."""

    def __init__(self, box: np.ndarray, threshold: float = 15.0, tolerance: float = 0.005):
        """`threshold`: m per metre; `tolerance`: metres."""
        self.camera = overhead_camera(box)
        self.threshold, self.tolerance = threshold, tolerance
        self.previous: np.ndarray | None = None

    def check(self, state: dict) -> float | None:
        """The share of pixels changed since the last check (None at the first), from a model
        state (model.npz's arrays)."""
        from pipeline.nerf.depth_renderer import DensityModel, DepthConfig, DepthRenderer

        model = DensityModel.from_state(state)
        tolerance = self.tolerance / model.metres_per_unit
        depth = DepthRenderer(model, DepthConfig(threshold=self.threshold)).render(self.camera, threshold_only=True)
        depth = depth["threshold"]
        share = None if self.previous is None else changed_share(self.previous, depth, tolerance)
        self.previous = depth
        return share
