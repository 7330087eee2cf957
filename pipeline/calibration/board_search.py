"""Board markers the decoder missed, found from a first pose: every marker of the board is
projected into the image, its corners refined by edge fitting where it lies wholly in view, and
kept where its bits read as its id's. Seen at a grazing angle or small, a marker is often too
few pixels to decode but not too few to fit and to check once its id is known; a view that
decoded one or two markers, or markers that disagree (one seen through glass), is registered so.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.calibration.bundle import Intrinsics
from pipeline.calibration.markers import BoardSpec, Detection, aruco_dictionary, refine_edges, srgb_to_linear

MAX_WRONG_BITS = 2
"""Of a 4 x 4 marker's 16 inner bits, how many may read wrong (blur at a grazing angle)."""
MAX_MOVE_PX = 2.5
"""How far edge fitting may move a projected corner: farther, it has fitted another edge."""
MIN_AREA_PX = 40.0
"""A projected marker smaller than this (pixels) is not looked for."""
BORDER_PX = 2.0
"""A projected marker's corners must lie this far inside the image."""


def marker_bits(dictionary: cv2.aruco.Dictionary, marker_id: int) -> np.ndarray:
    """(n, n) the inner bits of a marker (1 white), in the order of its image's rows."""
    return cv2.aruco.Dictionary.getBitsFromByteList(dictionary.bytesList[marker_id:marker_id + 1],
                                                     dictionary.markerSize)


def bits_agree(gray: np.ndarray, corners: np.ndarray, bits: np.ndarray, samples: int = 8) -> bool:
    """Whether the marker whose image corners (4, 2; top-left first, pixel centres at integers)
    are `corners` reads as `bits` in the 8-bit image `gray`: its black border dark, at most
    MAX_WRONG_BITS inner bits wrong, and enough contrast to tell."""
    cells = len(bits) + 2
    side = cells * samples
    target = np.array([[0, 0], [side, 0], [side, side], [0, side]], np.float32) - 0.5
    h = cv2.getPerspectiveTransform(corners.astype(np.float32), target)
    warped = cv2.warpPerspective(gray.astype(np.float32), h, (side, side), flags=cv2.INTER_LINEAR)
    # Each cell's middle only: its edges blur into the neighbours'.
    lo, hi = samples * 3 // 8, samples - samples * 3 // 8
    cell = warped.reshape(cells, samples, cells, samples)[:, lo:hi, :, lo:hi].mean((1, 3))
    dark, bright = np.percentile(cell, 10), np.percentile(cell, 90)
    if bright - dark < 25:
        return False
    white = cell > (dark + bright) / 2
    border = white[0].sum() + white[-1].sum() + white[1:-1, 0].sum() + white[1:-1, -1].sum()
    return border <= 3 and int((white[1:-1, 1:-1] != bits.astype(bool)).sum()) <= MAX_WRONG_BITS


def projected_markers(gray: np.ndarray, linear: np.ndarray, board: BoardSpec, dictionary: cv2.aruco.Dictionary,
                      intr: Intrinsics, w2c: np.ndarray) -> Detection:
    """The board's markers that the pose `w2c` (OpenCV, world-to-camera) puts wholly in view,
    their corners refined by edge fitting, those whose fit held and whose bits agree."""
    h, w = gray.shape
    rvec = cv2.Rodrigues(w2c[:3, :3])[0]
    candidates, world, ids = [], [], []
    for mid, corners in board.corners.items():
        depth = corners @ w2c[2, :3] + w2c[2, 3]
        if np.any(depth <= 1e-3):
            continue
        px = cv2.projectPoints(corners, rvec, w2c[:3, 3], intr.K, intr.dist)[0].reshape(4, 2)
        inside = (px >= BORDER_PX).all() and (px[:, 0] <= w - 1 - BORDER_PX).all() and (px[:, 1] <= h - 1 - BORDER_PX).all()
        if not inside or cv2.contourArea(px.astype(np.float32)) < MIN_AREA_PX:
            continue
        candidates.append(px)
        world.append(corners)
        ids.append(mid)
    if not candidates:
        return Detection(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, int))
    guess = Detection(np.concatenate(candidates), np.concatenate(world), np.repeat(ids, 4))
    fitted = refine_edges(linear, guess).image_points.reshape(-1, 4, 2)
    keep = []
    for k, (mid, px) in enumerate(zip(ids, candidates)):
        move = np.linalg.norm(fitted[k] - px, axis=1)
        if np.all(move == 0) or move.max() > MAX_MOVE_PX:
            continue  # the edges could not be fitted, or fitted something else
        if bits_agree(gray, fitted[k], marker_bits(dictionary, mid)):
            keep.append(k)
    return Detection(fitted[keep].reshape(-1, 2), np.array(world)[keep].reshape(-1, 3),
                     np.repeat(np.array(ids, int)[keep], 4))


def single_marker_poses(det: Detection, intr: Intrinsics) -> list[np.ndarray]:
    """World-to-camera poses, two per marker of `det` (planar PnP, IPPE, on its 4 corners),
    those that put the board in front of the camera: first guesses where few markers are seen."""
    poses = []
    for start in range(0, len(det.image_points), 4):
        sl = slice(start, start + 4)
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(det.world_points[sl], det.image_points[sl], intr.K, intr.dist,
                                                 flags=cv2.SOLVEPNP_IPPE)
        for rvec, tvec in zip(rvecs[:n], tvecs[:n]):
            if tvec[2, 0] > 0:
                w2c = np.eye(4)
                w2c[:3, :3], w2c[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
                poses.append(w2c)
    return poses


def pose_from_board(gray: np.ndarray, decoded: Detection, board: BoardSpec, intr: Intrinsics,
                    min_markers: int, rounds: int = 3) -> tuple[np.ndarray, Detection] | None:
    """A world-to-camera pose and the markers it rests on, for a view whose decoded markers
    alone gave none: each decoded marker's two planar-PnP solutions are tried as first poses
    (single_marker_poses), the board's markers searched for with each (projected_markers) and
    the pose refitted to what was found, `rounds` times; the first pose that finds the most
    markers wins. None when none finds `min_markers` markers."""
    dictionary = aruco_dictionary(board.dictionary)
    linear = srgb_to_linear(gray)
    best = None
    for w2c in single_marker_poses(decoded, intr):
        rvec, tvec = cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3].reshape(3, 1).copy()
        found = None
        for _ in range(rounds):
            w2c = np.eye(4)
            w2c[:3, :3], w2c[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
            found = projected_markers(gray, linear, board, dictionary, intr, w2c)
            if found.n_markers < max(min_markers, 2):
                found = None
                break
            ok, rvec, tvec = cv2.solvePnP(found.world_points, found.image_points, intr.K, intr.dist, rvec.copy(),
                                          tvec.copy(), useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
            if not ok or tvec[2, 0] <= 0:
                found = None
                break
        if found is not None and (best is None or found.n_markers > best[1].n_markers):
            w2c = np.eye(4)
            w2c[:3, :3], w2c[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
            best = (w2c, found)
    return best
