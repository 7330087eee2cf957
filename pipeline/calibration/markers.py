"""ArUco marker detection and matching to a board description (marker ids and world corners)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


@dataclass
class BoardSpec:
    dictionary: str
    corners: dict[int, np.ndarray]
    """marker id -> (4, 3) world corners in OpenCV's order (TL, TR, BR, BL of the marker image)."""

    @staticmethod
    def load(path: Path) -> "BoardSpec":
        doc = json.loads(Path(path).read_text())
        if not hasattr(cv2.aruco, doc.get("dictionary", "")):
            raise ValueError(f"{path}: unknown ArUco dictionary {doc.get('dictionary')!r}")
        corners = {}
        for m in doc.get("markers", []):
            c = np.asarray(m["corners"], dtype=np.float64)
            if c.shape != (4, 3):
                raise ValueError(f"{path}: marker {m.get('id')} needs 4 corners of 3 coordinates")
            corners[int(m["id"])] = c
        if not corners:
            raise ValueError(f"{path}: no markers")
        return BoardSpec(doc["dictionary"], corners)


@dataclass
class Detection:
    """The board corners seen in one image: (n, 2) pixel positions (OpenCV convention, pixel
    centres at integers) and their (n, 3) world positions, with the marker id of each."""

    image_points: np.ndarray
    world_points: np.ndarray
    marker_ids: np.ndarray

    @property
    def n_markers(self) -> int:
        return len(set(self.marker_ids.tolist()))


def make_detector(dictionary: str) -> cv2.aruco.ArucoDetector:
    """OpenCV's detector, tuned for small markers on a textured table: a wider range of adaptive
    threshold windows, smaller markers accepted (DETECT_UPSAMPLE makes them twice as large) and more
    border bits allowed wrong (the board's checker texture touches the markers' black border)."""
    params = cv2.aruco.DetectorParameters()
    params.adaptiveThreshWinSizeMin = 3
    params.adaptiveThreshWinSizeMax = 53
    params.adaptiveThreshWinSizeStep = 4
    params.minMarkerPerimeterRate = 0.01
    params.polygonalApproxAccuracyRate = 0.05
    params.perspectiveRemovePixelPerCell = 8
    params.maxErroneousBitsInBorderRate = 0.5
    params.errorCorrectionRate = 0.8
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 3
    params.cornerRefinementMaxIterations = 50
    params.cornerRefinementMinAccuracy = 0.01
    return cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), params)


def aruco_dictionary(name: str):
    """OpenCV's predefined ArUco dictionary of that name (a board's `dictionary`, e.g. DICT_4X4_50)."""
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


DETECT_UPSAMPLE = 2
"""Markers are found in the image enlarged this many times (cubic): at 320 x 240 a marker seen
from above is some 40 pixels wide and its 4 x 4 bits are too few pixels each to be read
reliably. Their corners are then refined by edge fitting in the original image."""


def detect(gray: np.ndarray, board: BoardSpec, detector: cv2.aruco.ArucoDetector, refine: bool = True) -> Detection:
    """Markers of the board found in an 8-bit sRGB grayscale image (ids not on the board are
    ignored), their corners refined by edge fitting (see refine_edges)."""
    up = cv2.resize(gray, None, fx=DETECT_UPSAMPLE, fy=DETECT_UPSAMPLE, interpolation=cv2.INTER_CUBIC)
    corners, ids, _ = detector.detectMarkers(up)
    img_pts, world_pts, mids = [], [], []
    if ids is not None:
        for c, i in zip(corners, ids.ravel()):
            if int(i) in board.corners:
                # pixel centres: (i + 0.5) / s - 0.5 in the original image
                img_pts.append((c.reshape(4, 2) + 0.5) / DETECT_UPSAMPLE - 0.5)
                world_pts.append(board.corners[int(i)])
                mids += [int(i)] * 4
    if not img_pts:
        return Detection(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, int))
    det = Detection(np.concatenate(img_pts).astype(np.float64), np.concatenate(world_pts), np.array(mids))
    return refine_edges(srgb_to_linear(gray), det) if refine else det


EDGE_LEVEL_PX = 1.0
"""How far either side of an edge crossing its dark and bright levels are read, pixels: past
most of a pixel's blur, and short of what lies farther out (the marker's inner bits inside, the
end of its white margin and the board's darker checker outside), which would move the halfway
level and the corners with it."""


def _crossing(row: np.ndarray, offsets: np.ndarray, lo: float, hi: float) -> float | None:
    """Where the profile `row` (sampled at `offsets`, dark first) first rises through halfway
    between `lo` and `hi`; None where there is no clear edge."""
    if hi - lo < 0.05:
        return None
    level = (lo + hi) / 2
    above = np.nonzero(row >= level)[0]
    if len(above) == 0 or above[0] == 0:
        return None
    j = above[0]
    frac = (level - row[j - 1]) / max(row[j] - row[j - 1], 1e-12)
    return float(offsets[j - 1] + frac * (offsets[j] - offsets[j - 1]))


def srgb_to_linear(gray8: np.ndarray) -> np.ndarray:
    """8-bit sRGB intensities -> linear light in [0, 1] (edges are symmetric only in linear light)."""
    x = gray8.astype(np.float64) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def refine_edges(linear: np.ndarray, det: Detection) -> Detection:
    """Corners as intersections of the four marker edges, each edge fitted to the points where
    the intensity profile across it crosses halfway between the dark and bright levels read just
    either side of the edge (EDGE_LEVEL_PX).

    OpenCV's corner refinement sits a few tenths of a pixel inside a marker's outer corners (a
    corner of a dark square is not the saddle point cornerSubPix looks for), which biases every
    camera's distance; edge fitting in linear light does not.
    """
    from scipy.ndimage import map_coordinates

    out = det.image_points.copy()
    for start in range(0, len(det.image_points), 4):
        c = det.image_points[start:start + 4]
        centre = c.mean(0)
        lines = []
        for k in range(4):
            a, b = c[k], c[(k + 1) % 4]
            length = float(np.linalg.norm(b - a))
            t = (b - a) / max(length, 1e-9)
            n = np.array([-t[1], t[0]])
            if np.dot(n, (a + b) / 2 - centre) < 0:
                n = -n
            reach = float(np.clip(0.12 * length, 1.0, 3.0))
            offsets = np.linspace(-reach, reach, int(reach * 8) + 1)
            s = np.linspace(0.15, 0.85, max(6, int(length / 2)))
            base = a[None, :] + s[:, None] * (b - a)[None, :]
            pts = base[:, None, :] + offsets[None, :, None] * n[None, None, :]
            prof = map_coordinates(linear, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=1,
                                   mode="nearest").reshape(len(s), len(offsets))
            edge = []
            q = max(1, len(offsets) // 5)
            for row, p0 in zip(prof, base):
                x = _crossing(row, offsets, row[:q].mean(), row[-q:].mean())
                if x is None:
                    continue
                # The levels again, read EDGE_LEVEL_PX either side of the crossing: the ends of
                # the profile may lie on the board's darker checker, which pulls the halfway
                # level, and every corner, inwards (the markers look smaller, the cameras farther).
                for _ in range(2):
                    lo = np.interp(x - EDGE_LEVEL_PX, offsets, row)
                    hi = np.interp(x + EDGE_LEVEL_PX, offsets, row)
                    x = _crossing(row, offsets, lo, hi)
                    if x is None:
                        break
                if x is not None:
                    edge.append(p0 + x * n)
            if len(edge) < 3:
                lines = None
                break
            e = np.array(edge)
            mu = e.mean(0)
            direction = np.linalg.svd(e - mu)[2][0]
            lines.append((mu, direction))
        if lines is None:
            continue
        for k in range(4):  # corner k joins edge k-1 and edge k
            (p1, d1), (p2, d2) = lines[k - 1], lines[k]
            m = np.array([d1, -d2]).T
            if abs(np.linalg.det(m)) < 1e-9:
                continue
            s1, _ = np.linalg.solve(m, p2 - p1)
            corner = p1 + s1 * d1
            if np.linalg.norm(corner - c[k]) < 3.0:  # a sanity bound on the correction
                out[start + k] = corner
    return Detection(out, det.world_points, det.marker_ids)
