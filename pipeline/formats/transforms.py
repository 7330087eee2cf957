"""transforms.json, the NeRF/Blender dataset convention that instant-ngp and nerfstudio read.

Shared intrinsics sit at the top level (`fl_x, fl_y, cx, cy, w, h`, and `camera_angle_x` for
readers that want only that); a frame may override any of them. `transform_matrix` is
camera-to-world with OpenGL axes (see pipeline/cameras.py). `file_path` is relative to the
file's folder.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.cameras import ROTATION_TOLERANCE, Camera, rigid_problem

INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")


UNPLACED_FILE = "transforms_unplaced.json"
"""A calibrate stage's training views that it could not place, with first guesses of their poses
(each frame's `guesses`, camera-to-world, best first, and `reason`), for the train stage to place
by its field."""


def write_transforms(path: Path, cameras: list[Camera], file_paths: list[str], extra: dict[str, Any] | None = None,
                     frame_extra: list[dict[str, Any]] | None = None) -> None:
    if len(cameras) != len(file_paths):
        raise ValueError("one file path per camera")
    doc: dict[str, Any] = {}
    shared = cameras and all(_intrinsics(c) == _intrinsics(cameras[0]) for c in cameras)
    if shared:
        c = cameras[0]
        doc.update(dict(zip(INTRINSIC_KEYS, _intrinsics(c))))
        doc["camera_angle_x"] = 2 * math.atan(c.width / (2 * c.fx))
        doc["camera_angle_y"] = 2 * math.atan(c.height / (2 * c.fy))
    doc.update(extra or {})
    frames = []
    for i, (cam, fp) in enumerate(zip(cameras, file_paths)):
        f: dict[str, Any] = {"file_path": fp, "transform_matrix": np.asarray(cam.c2w, dtype=float).tolist()}
        if not shared:
            f.update(dict(zip(INTRINSIC_KEYS, _intrinsics(cam))))
        if frame_extra:
            f.update(frame_extra[i])
        frames.append(f)
    doc["frames"] = frames
    path.write_text(json.dumps(doc, indent=1))


def cameras_by_image(path: Path) -> dict[Path, Camera]:
    """A transforms file's cameras keyed by their images' resolved paths (a scene's
    gt/transforms.json, to find the true pose of an image that another stage links or names)."""
    cams, paths, _ = read_transforms(path)
    return {p.resolve(): c for p, c in zip(paths, cams)}


def _intrinsics(c: Camera) -> tuple:
    return (float(c.fx), float(c.fy), float(c.cx), float(c.cy), int(c.width), int(c.height))


def read_transforms(path: Path) -> tuple[list[Camera], list[Path], dict[str, Any]]:
    """(cameras, image paths, the document) from a transforms.json.

    Raises ValueError (a one-line message naming the file and the frame) on a document that is
    not a transforms file; the values are not checked here (see `camera_problem`)."""
    doc = json.loads(Path(path).read_text())
    if not isinstance(doc, dict) or not isinstance(doc.get("frames", []), list):
        raise ValueError(f"{path}: not a transforms file (expected an object with a list of 'frames')")
    cams, files = [], []
    for i, f in enumerate(doc.get("frames", [])):
        if not isinstance(f, dict) or not isinstance(f.get("file_path"), str):
            raise ValueError(f"{path}: frame {i} is not an object with a 'file_path'")
        try:
            cams.append(_frame_camera(doc, f))
        except (KeyError, ValueError, TypeError, OverflowError, ZeroDivisionError) as e:
            what = f"no {e.args[0]!r}" if isinstance(e, KeyError) else str(e)
            raise ValueError(f"{path}: {frame_label(i, f['file_path'])}: {what}") from None
        files.append(Path(path).parent / f["file_path"])
    return cams, files, doc


def _frame_camera(doc: dict, f: dict) -> Camera:
    merged = {**doc, **f}
    w, h = int(merged["w"]), int(merged["h"])
    if "fl_x" in merged:
        fx = float(merged["fl_x"])
        fy = float(merged.get("fl_y", fx))
    elif "camera_angle_x" in merged:
        fx = fy = w / (2 * math.tan(float(merged["camera_angle_x"]) / 2))
    else:
        raise ValueError("no focal length (fl_x or camera_angle_x)")
    cx, cy = float(merged.get("cx", w / 2)), float(merged.get("cy", h / 2))
    try:
        c2w = np.array(f["transform_matrix"], dtype=np.float64)
    except (ValueError, TypeError):
        raise ValueError("transform_matrix is not a 4x4 array of numbers") from None
    return Camera(w, h, fx, fy, cx, cy, c2w)


def frame_label(index: int, file_path: str) -> str:
    """How messages name a frame: its index and its file_path as the file writes it."""
    return f"frame {index} ({file_path})"


FAR_FACTOR = 1000.0
"""A camera further from the scene box than this many times the box's size is refused."""


def camera_problem(cam: Camera, box: np.ndarray | None = None, tol: float = ROTATION_TOLERANCE) -> str | None:
    """What is wrong with a camera read from a transforms file, or None: intrinsics that are not
    positive and finite, a camera-to-world that is not a rigid 4x4 (finite, last row [0, 0, 0, 1],
    an orthonormal rotation of determinant +1), or, with the scene box (2, 3), a camera absurdly
    far from it."""
    if not (cam.width > 0 and cam.height > 0):
        return f"image size w = {cam.width}, h = {cam.height}; expected positive pixel counts"
    for name, value in (("fl_x", cam.fx), ("fl_y", cam.fy)):
        if not (math.isfinite(value) and value > 0):
            return f"{name} = {value}; expected a positive focal length in pixels"
    for name, value in (("cx", cam.cx), ("cy", cam.cy)):
        if not math.isfinite(value):
            return f"{name} = {value}; expected a finite principal point"
    m = np.asarray(cam.c2w, dtype=np.float64)
    problem = rigid_problem(m, tol)
    if problem:
        return f"transform_matrix {problem}"
    if box is not None:
        t = m[:3, 3]
        size = float(np.linalg.norm(box[1] - box[0]))
        away = float(np.linalg.norm(np.maximum(0.0, np.maximum(box[0] - t, t - box[1]))))
        if away > FAR_FACTOR * size:
            return (f"camera position {np.round(t, 3).tolist()} lies {away:.3g} from the scene box (aabb), more "
                    f"than {FAR_FACTOR:g} x its size {size:.3g}: wrong units?")
        return _view_problem(cam, m, box)
    return None


MIN_BOX_IMAGE = 0.02
"""Least share of the image's larger side the scene box's image must span: less (a 0.5 m box seen
from 500 m) means poses and box in different units, such as millimetres and metres."""


def _view_problem(cam: Camera, m: np.ndarray, box: np.ndarray) -> str | None:
    """A camera that cannot see the scene box: the whole box behind it (a flipped pose, such as
    OpenCV's axes read as OpenGL's), or in front of it but wholly outside its image. A camera
    with the box on both sides of it (inside or beside it) passes."""
    corners = np.array([[box[i][0], box[j][1], box[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    cam_pts = (corners - m[:3, 3]) @ m[:3, :3]  # camera axes, OpenGL: the view along -z
    ahead = -cam_pts[:, 2]
    if np.all(ahead <= 0):
        return "the scene box (aabb) lies wholly behind the camera: a flipped pose (OpenCV axes read as OpenGL's?)"
    if np.any(ahead <= 0):
        return None
    u = cam.cx + cam.fx * cam_pts[:, 0] / ahead
    v = cam.cy - cam.fy * cam_pts[:, 1] / ahead
    if u.max() < 0 or u.min() > cam.width or v.max() < 0 or v.min() > cam.height:
        return "the scene box (aabb) lies wholly outside the camera's image: a pose turned away from the scene"
    extent = max(u.max() - u.min(), v.max() - v.min())
    if extent < MIN_BOX_IMAGE * max(cam.width, cam.height):
        return (f"the scene box (aabb) spans only {extent:.2g} px of the camera's {cam.width} x {cam.height} image: "
                "poses in other units than the box?")
    return None


def usable_box(doc: dict[str, Any]) -> np.ndarray | None:
    """The document's scene box "aabb" as a (2, 3) array with min < max on each axis, or None."""
    try:
        box = np.asarray(doc.get("aabb") or [], dtype=np.float64)
    except (ValueError, TypeError):
        return None
    if box.shape != (2, 3) or not np.all(np.isfinite(box)) or np.any(box[1] <= box[0]):
        return None
    return box
