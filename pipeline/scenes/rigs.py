"""Camera rigs: camera-to-world poses (OpenGL axes) aimed at the scene."""

from __future__ import annotations

import math

import numpy as np

from pipeline.cameras import look_at


def hemisphere(radius: float, elevations_deg: list[float], per_ring: int | list[int],
               target=(0.0, 0.0, 0.05)) -> list[np.ndarray]:
    """Rings of cameras at several elevations, all aimed at `target`; rings are staggered."""
    counts = per_ring if isinstance(per_ring, list) else [per_ring] * len(elevations_deg)
    if len(counts) != len(elevations_deg):
        raise ValueError("per_ring needs one count per elevation")
    target = np.asarray(target, dtype=np.float64)
    poses = []
    for ring, (elev, count) in enumerate(zip(elevations_deg, counts)):
        e = math.radians(elev)
        for k in range(count):
            az = 2 * math.pi * (k + 0.5 * (ring % 2)) / count
            eye = target + radius * np.array([math.cos(e) * math.cos(az), math.cos(e) * math.sin(az), math.sin(e)])
            poses.append(look_at(eye, target))
    return poses


def workcell_grid(n: int, size: float = 2.0, height: float = 1.0, target=(0.0, 0.0, 0.0)) -> list[np.ndarray]:
    """The paper's workcell: n x n cameras on a size x size grid `height` above the table,
    all aimed at its centre (n from 2 to 13)."""
    if not 2 <= n <= 13:
        raise ValueError(f"workcell grids are 2x2 to 13x13, got {n}")
    offsets = (np.arange(n) / (n - 1) - 0.5) * size
    return [look_at((x, y, height), target) for y in offsets for x in offsets]


def explicit(poses: list[dict]) -> list[np.ndarray]:
    """Poses given as {eye, target[, up]} or {matrix} (a 4x4 camera-to-world)."""
    out = []
    for i, p in enumerate(poses):
        if "matrix" in p:
            m = np.asarray(p["matrix"], dtype=np.float64)
            if m.shape != (4, 4):
                raise ValueError(f"pose {i}: matrix must be 4x4")
            out.append(m)
        else:
            out.append(look_at(p["eye"], p.get("target", (0, 0, 0)), p.get("up", (0, 0, 1))))
    return out
