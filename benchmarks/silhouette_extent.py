"""How far a depth map inflates an object: the largest patch of pixels whose world point stands more
than 4 mm over the table (z = 0), its extent along the world's x and y and its highest point, for
the scene's true depth and for each map given, all seen by the depth stage's camera.

    python benchmarks/silhouette_extent.py DEPTH_STAGE_OUTPUT [MAP ...]

DEPTH_STAGE_OUTPUT is a depth stage's folder (camera.json and truth.npy, besides its own
threshold.npy, which is scored too). A MAP is a .npy of z-depth in metres (NaN where none) or a
key of train_robustness.py's depths.npz (PATH:KEY, 0.1 mm steps, 0 where none).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from pipeline.cameras import Camera  # noqa: E402
from pipeline.grasp.collision import depth_to_points  # noqa: E402

STANDING = 0.004
"""Metres over the table from which a pixel counts as the object's."""


def load_map(text: str) -> np.ndarray:
    path, _, key = text.partition(":")
    if not key:
        return np.load(path).astype(np.float64)
    depth = np.load(path)[key].astype(np.float64) * 1e-4
    return np.where(depth > 0, depth, np.nan)


def extent(depth: np.ndarray, camera: Camera) -> str:
    h, w = depth.shape
    grid = np.full((h, w, 3), np.nan)
    flat = depth.reshape(-1)
    keep = np.isfinite(flat) & (flat > 0)
    grid.reshape(-1, 3)[keep] = depth_to_points(depth, camera.fx, camera.fy, camera.cx, camera.cy, camera.c2w)
    standing = np.nan_to_num(grid[..., 2], nan=-1.0) > STANDING
    labels, n = ndimage.label(standing)
    if n == 0:
        return "nothing stands over 4 mm"
    sizes = ndimage.sum(standing, labels, range(1, n + 1))
    patch = grid[labels == np.argmax(sizes) + 1]
    size = 1000 * (patch[:, :2].max(0) - patch[:, :2].min(0))
    others = int(standing.sum() - sizes.max())
    return (f"{size[0]:5.1f} x {size[1]:5.1f} mm, top {1000 * patch[:, 2].max():5.1f} mm, {len(patch)} px; "
            f"{n - 1} other patches ({others} px)")


def main() -> None:
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    folder = Path(sys.argv[1])
    camera = Camera.from_json(json.loads((folder / "camera.json").read_text()))
    rows = [("truth", np.load(folder / "truth.npy"))]
    if (folder / "threshold.npy").is_file():
        rows.append(("the stage's threshold", np.load(folder / "threshold.npy")))
    rows += [(text, load_map(text)) for text in sys.argv[2:]]
    for name, depth in rows:
        print(f"{name}: {extent(depth, camera)}")


if __name__ == "__main__":
    main()
