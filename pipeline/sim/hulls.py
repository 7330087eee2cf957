"""Convex decompositions of concave objects (glassware) for pybullet, which collides a dynamic
body only as convex pieces: CoACD's collision-aware decomposition, one `o` group per hull in an
OBJ file (pybullet makes one convex shape per group).

CoACD keeps a tumbler's 2 mm wall within about 1 mm of the mesh, where pybullet's own V-HACD
(resolution 1e5) thickened it to about 8 mm and blocked the cavity less well; that decides whether
a finger fits inside a glass.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

THRESHOLD = 0.05
"""CoACD's concavity threshold (its default): lower gives more, tighter hulls."""


def convex_hulls(mesh: trimesh.Trimesh, threshold: float = THRESHOLD, seed: int = 0) -> list[trimesh.Trimesh]:
    """The mesh's approximate convex decomposition (deterministic for a seed)."""
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)),
                            threshold=threshold, seed=seed)
    return [trimesh.Trimesh(np.asarray(v), np.asarray(f), process=False) for v, f in parts]


def write_hulls(path: Path, hulls: list[trimesh.Trimesh]) -> Path:
    """One OBJ file with an `o hullK` group per hull."""
    lines, base = [], 1
    for k, h in enumerate(hulls):
        lines.append(f"o hull{k}")
        lines += [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in h.vertices]
        lines += [f"f {a + base} {b + base} {c + base}" for a, b, c in h.faces]
        base += len(h.vertices)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path
