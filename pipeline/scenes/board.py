"""The printed board on the table: ArUco markers around a checkered work area.

The texture is what the renderer samples (row 0 at the board's lowest y); `board.json`
records each marker's id and world corners in OpenCV's order (top-left, top-right,
bottom-right, bottom-left of the marker image, whose top points to world +y).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

DICTIONARY = "DICT_4X4_50"


@dataclass
class Board:
    texture: np.ndarray
    """(rows, cols, 3) float32 linear albedo."""
    origin: tuple[float, float]
    """World (x, y) of the texture's first row and column."""
    size: tuple[float, float]
    markers: list[dict]

    def to_json(self) -> dict:
        return {"dictionary": DICTIONARY, "marker_size": self.markers[0]["size"] if self.markers else 0.0,
                "plane": "z = 0 (table top)", "corner_order": "top-left, top-right, bottom-right, bottom-left",
                "markers": [{"id": m["id"], "corners": m["corners"]} for m in self.markers]}


def make_board(half: float = 0.3, marker: float = 0.09, slots: int = 5, px_per_m: float = 1600.0,
               checker: float = 0.01) -> Board:
    """A square board of side 2*half: markers in the outer ring of a slots x slots grid,
    a light checker of `checker` metres inside (so refraction through glass shows)."""
    n = int(round(2 * half * px_per_m))
    ys, xs = np.mgrid[0:n, 0:n]
    wx = -half + (xs + 0.5) / px_per_m
    wy = -half + (ys + 0.5) / px_per_m
    check = ((np.floor(wx / checker) + np.floor(wy / checker)) % 2).astype(np.float32)
    tex = np.empty((n, n, 3), np.float32)
    tex[...] = (0.80 - 0.22 * check)[..., None] * np.array([1.0, 0.98, 0.95], np.float32)
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, DICTIONARY))
    pitch = 2 * half / slots
    markers = []
    mid = 0
    for j in range(slots):
        for i in range(slots):
            if 0 < i < slots - 1 and 0 < j < slots - 1:
                continue  # the inner slots are the work area
            cx = -half + (i + 0.5) * pitch
            cy = -half + (j + 0.5) * pitch
            quiet = 0.6 * (pitch - marker)  # white margin around each marker
            x0, y0 = cx - marker / 2, cy - marker / 2
            c0, r0 = int(round((x0 + half) * px_per_m)), int(round((y0 + half) * px_per_m))
            side = int(round(marker * px_per_m))
            q = int(round(quiet / 2 * px_per_m))
            tex[max(r0 - q, 0):r0 + side + q, max(c0 - q, 0):c0 + side + q] = 0.85
            img = cv2.aruco.generateImageMarker(dictionary, mid, side)
            tex[r0:r0 + side, c0:c0 + side] = (0.03 + 0.82 * (img[::-1] / 255.0))[..., None]
            x1, y1 = x0 + side / px_per_m, y0 + side / px_per_m
            markers.append({"id": mid, "size": side / px_per_m,
                            "corners": [[x0, y1, 0.0], [x1, y1, 0.0], [x1, y0, 0.0], [x0, y0, 0.0]]})
            mid += 1
    # The markers' corners are snapped to texture pixels: record them where they really are.
    for m in markers:
        m["corners"] = [[round((v + half) * px_per_m) / px_per_m - half if k < 2 else v for k, v in enumerate(c)]
                        for c in m["corners"]]
    return Board(tex, (-half, -half), (2 * half, 2 * half), markers)
