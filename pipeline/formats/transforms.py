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

from pipeline.cameras import Camera

INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")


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


def _intrinsics(c: Camera) -> tuple:
    return (float(c.fx), float(c.fy), float(c.cx), float(c.cy), int(c.width), int(c.height))


def read_transforms(path: Path) -> tuple[list[Camera], list[Path], dict[str, Any]]:
    """(cameras, image paths, the document) from a transforms.json."""
    doc = json.loads(Path(path).read_text())
    cams, files = [], []
    for i, f in enumerate(doc.get("frames", [])):
        merged = {**doc, **f}
        w, h = int(merged["w"]), int(merged["h"])
        if "fl_x" in merged:
            fx = float(merged["fl_x"])
            fy = float(merged.get("fl_y", fx))
        elif "camera_angle_x" in merged:
            fx = fy = w / (2 * math.tan(float(merged["camera_angle_x"]) / 2))
        else:
            raise ValueError(f"{path}: frame {i} has no focal length (fl_x or camera_angle_x)")
        cx, cy = float(merged.get("cx", w / 2)), float(merged.get("cy", h / 2))
        cams.append(Camera(w, h, fx, fy, cx, cy, np.array(f["transform_matrix"], dtype=np.float64)))
        files.append(Path(path).parent / f["file_path"])
    return cams, files, doc
