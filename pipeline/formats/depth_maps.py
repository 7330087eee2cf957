"""Depth maps on disk: float32 metres in .npy (NaN holes, the contract between stages), 16-bit
millimetre PNGs (0 = hole, as depth cameras write them), and binary PLY point clouds in the world
frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.cameras import Camera, pixel_directions


def write_depth_mm_png(path: Path, depth: np.ndarray) -> None:
    """(h, w) metres -> uint16 millimetres; holes and depths beyond 65.535 m are 0."""
    import cv2

    mm = np.where(np.isfinite(depth), np.round(depth * 1000.0), 0.0)
    mm = np.where((mm > 0) & (mm < 65536), mm, 0).astype(np.uint16)
    if not cv2.imwrite(str(path), mm):
        raise OSError(f"could not write {path}")


def backproject(depth: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(k, 3) world points of the finite pixels of a z-depth image, and their (k,) flat pixel
    indices."""
    rays = pixel_directions(camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)
    valid = np.isfinite(depth)
    cam_points = rays[valid] * depth[valid][:, None]  # the rays have z = -1: z-depth times ray
    world = cam_points @ camera.c2w[:3, :3].T + camera.c2w[:3, 3]
    return world, np.flatnonzero(valid)


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of (k, 3) points with optional (k, 3) uint8 colours."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(len(points), dtype=fields)
    for k, name in enumerate("xyz"):
        data[name] = points[:, k]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        for k, name in enumerate(("red", "green", "blue")):
            data[name] = colors[:, k]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())


def read_ply_points(path: Path) -> np.ndarray:
    """(k, 3) float32 points of a PLY written by write_ply."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    lines = raw[:end].decode("ascii").splitlines()
    count = int(next(line for line in lines if line.startswith("element vertex")).split()[-1])
    colored = any(line.endswith(" red") for line in lines)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("r", "u1"), ("g", "u1"), ("b", "u1")] if colored else [])
    data = np.frombuffer(raw[end:], dtype=fields, count=count)
    return np.stack([data["x"], data["y"], data["z"]], 1)
