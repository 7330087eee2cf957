"""Convex decompositions of concave objects (glassware) for pybullet, which collides a dynamic
body only as convex pieces: CoACD's collision-aware decomposition, one `o` group per hull in an
OBJ file (pybullet makes one convex shape per group).

CoACD keeps a tumbler's 2 mm wall within about 1 mm of the mesh, where pybullet's own V-HACD
(resolution 1e5) thickened it to about 8 mm and blocked the cavity less well; that decides whether
a finger fits inside a glass.

A decomposition takes seconds to tens of seconds an object (the default clutter's four: 35-45 s
on 2 cores), and a scene re-rendered with other cameras decomposes the same meshes again, so
write_convex_hulls keeps each result in a cache folder by the mesh's content, the settings and
CoACD's version: DEXNERF_CACHE_DIR, else ~/.cache/dexnerf (hulls/ within it); DEXNERF_CACHE_DIR=off
keeps none.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from importlib import metadata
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


def cache_dir() -> Path | None:
    """Where decompositions are kept between runs, or None (DEXNERF_CACHE_DIR=off)."""
    setting = os.environ.get("DEXNERF_CACHE_DIR", "")
    if setting.lower() == "off":
        return None
    return (Path(setting) if setting else Path.home() / ".cache" / "dexnerf") / "hulls"


def write_convex_hulls(path: Path, mesh: trimesh.Trimesh, threshold: float = THRESHOLD, seed: int = 0) -> Path:
    """write_hulls(path, convex_hulls(mesh, threshold, seed)), the decomposition taken from the
    cache where this mesh was decomposed with these settings before (and put there otherwise; a
    cache that cannot be written is passed over)."""
    folder = cache_dir()
    key = hashlib.sha256()
    key.update(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
    key.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    key.update(f"{threshold!r} {seed} coacd {metadata.version('coacd')} obj 1".encode())
    cached = folder / f"{key.hexdigest()}.obj" if folder else None
    path = Path(path)
    if cached is not None and cached.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(cached, path)
        return path
    write_hulls(path, convex_hulls(mesh, threshold, seed))
    if cached is not None:
        part = None
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=folder, suffix=".part", delete=False) as tmp:
                part = Path(tmp.name)
                tmp.write(path.read_bytes())
            os.replace(part, cached)  # whole or not at all, should two runs write at once
        except OSError:
            if part is not None:
                part.unlink(missing_ok=True)
    return path
