"""COLMAP's text model: cameras.txt, images.txt, points3D.txt.

COLMAP stores world-to-camera poses (quaternion qw qx qy qz, translation) in OpenCV axes with
pixel centres at integer + 0.5 of its own convention, i.e. the principal point is measured
from the image corner, as in our convention. See https://colmap.github.io/format.html.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

# model name -> parameter names, in COLMAP's order
MODELS = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}


@dataclass
class ColmapCamera:
    id: int
    model: str
    width: int
    height: int
    params: list[float]

    def intrinsics(self) -> dict[str, float]:
        """fx, fy, cx, cy, k1, k2 (missing ones are 0; fx = fy = f for the SIMPLE models)."""
        values = dict(zip(MODELS[self.model], self.params))
        if "f" in values:
            values["fx"] = values["fy"] = values.pop("f")
        return {k: float(values.get(k, 0.0)) for k in ("fx", "fy", "cx", "cy", "k1", "k2")}


@dataclass
class ColmapImage:
    id: int
    qvec: np.ndarray
    """(4,) qw, qx, qy, qz of the world-to-camera rotation."""
    tvec: np.ndarray
    camera_id: int
    name: str
    points2d: list[tuple[float, float, int]] = field(default_factory=list)

    def world_to_camera(self) -> np.ndarray:
        w, x, y, z = self.qvec
        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
        m[:3, 3] = self.tvec
        return m


def _lines(path: Path) -> list[str]:
    return [l.strip() for l in path.read_text().splitlines() if l.strip() and not l.lstrip().startswith("#")]


def read_model(folder: Path) -> tuple[dict[int, ColmapCamera], list[ColmapImage], np.ndarray]:
    """(cameras by id, images, points (n, 3)) from a COLMAP text model folder."""
    folder = Path(folder)
    for name in ("cameras.txt", "images.txt"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder}: no {name} (expected a COLMAP text model)")
    cameras = {}
    for line in _lines(folder / "cameras.txt"):
        parts = line.split()
        cid, model, w, h = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
        if model not in MODELS:
            raise ValueError(f"{folder / 'cameras.txt'}: camera {cid} has model {model}; "
                             f"supported: {', '.join(MODELS)}")
        cameras[cid] = ColmapCamera(cid, model, w, h, [float(v) for v in parts[4:]])
    images = []
    # images.txt: two lines per image; the second (2D points) may be empty, so read raw lines.
    raw = [l.rstrip("\n") for l in (folder / "images.txt").read_text().splitlines() if not l.startswith("#")]
    i = 0
    while i < len(raw):
        if not raw[i].strip():
            i += 1
            continue
        parts = raw[i].split()
        img = ColmapImage(int(parts[0]), np.array([float(v) for v in parts[1:5]]),
                          np.array([float(v) for v in parts[5:8]]), int(parts[8]), " ".join(parts[9:]))
        pts = raw[i + 1].split() if i + 1 < len(raw) else []
        img.points2d = [(float(pts[k]), float(pts[k + 1]), int(pts[k + 2])) for k in range(0, len(pts) - 2, 3)]
        images.append(img)
        i += 2
    points = np.zeros((0, 3))
    if (folder / "points3D.txt").is_file():
        rows = [l.split() for l in _lines(folder / "points3D.txt")]
        if rows:
            points = np.array([[float(v) for v in r[1:4]] for r in rows])
    return cameras, images, points


def write_model(folder: Path, cameras: list[ColmapCamera], images: list[ColmapImage],
                points: np.ndarray | None = None) -> None:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "cameras.txt", "w") as f:
        f.write("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        for c in cameras:
            f.write(f"{c.id} {c.model} {c.width} {c.height} " + " ".join(repr(float(p)) for p in c.params) + "\n")
    with open(folder / "images.txt", "w") as f:
        f.write("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for im in images:
            f.write(f"{im.id} " + " ".join(repr(float(v)) for v in (*im.qvec, *im.tvec)) + f" {im.camera_id} {im.name}\n")
            f.write(" ".join(f"{x!r} {y!r} {pid}" for x, y, pid in im.points2d) + "\n")
    with open(folder / "points3D.txt", "w") as f:
        f.write("# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]\n")
        for k, p in enumerate(points if points is not None else []):
            f.write(f"{k + 1} {p[0]!r} {p[1]!r} {p[2]!r} 128 128 128 0.0\n")


def image_from_world_to_camera(image_id: int, camera_id: int, name: str, w2c: np.ndarray) -> ColmapImage:
    x, y, z, w = Rotation.from_matrix(w2c[:3, :3]).as_quat()
    q = np.array([w, x, y, z])
    if q[0] < 0:
        q = -q
    return ColmapImage(image_id, q, np.asarray(w2c[:3, 3], dtype=float), camera_id, name)
