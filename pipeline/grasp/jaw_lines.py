"""A planned grasp drawn on a depth picture: the closing line across the opening, with a short
bar at each jaw across it."""

from __future__ import annotations

import numpy as np


def draw_jaws(rgb: np.ndarray, u: float, v: float, angle: float, half: float, color, thickness: int) -> None:
    """Draw, in place on (h, w, 3) uint8 `rgb`, a grasp centred at pixel (u, v) whose closing axis
    makes `angle` (radians) with the image's u axis, its jaws `half` pixels either side."""
    import cv2

    du, dv = np.cos(angle) * half, np.sin(angle) * half
    a, b = (int(u - du), int(v - dv)), (int(u + du), int(v + dv))
    cv2.line(rgb, a, b, color, thickness, cv2.LINE_AA)
    for end in (a, b):
        cv2.line(rgb, (int(end[0] - dv / 4), int(end[1] + du / 4)), (int(end[0] + dv / 4), int(end[1] - du / 4)),
                 color, thickness, cv2.LINE_AA)
