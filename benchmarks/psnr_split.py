"""Where a trained NeRF's held-out error lies: each held-out view's PSNR over all pixels, off the
scene's objects and on them (the scene's `gt/mask`), and, given references rendered again with
more samples (`benchmarks/clean_references.toml`), the same against those and the references'
own noise. Reads the train stage's 8-bit test renders (`test/NNN.png`), so the first column can
differ from the stage's `psnr_test_per_view` (float renders) by a few hundredths of a dB.

    python benchmarks/psnr_split.py outputs/dexnerf/train [--scene DIR] [--clean DIR]

`--scene` defaults to the train folder's sibling `scene`.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np


def _db(mse: float) -> float:
    return -10 * math.log10(max(mse, 1e-12))


def _read(path: Path, flags: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise SystemExit(f"psnr_split: cannot read {path}")
    return img


def _image(path: Path) -> np.ndarray:
    return _read(path, cv2.IMREAD_COLOR).astype(np.float64) / 255.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("train", type=Path, help="a train stage's output folder (with test/)")
    ap.add_argument("--scene", type=Path, help="its scene stage's folder (default: TRAIN/../scene)")
    ap.add_argument("--clean", type=Path, help="a scene folder of the same views at more spp")
    a = ap.parse_args()
    scene = a.scene or a.train.parent / "scene"
    if not (scene / "transforms_test.json").is_file():
        raise SystemExit(f"psnr_split: {scene / 'transforms_test.json'} is missing (give the scene stage's folder with --scene)")
    frames = json.loads((scene / "transforms_test.json").read_text())["frames"]
    if not (a.train / "test").is_dir():
        raise SystemExit(f"psnr_split: {a.train / 'test'} is missing (a train stage with held-out views writes it)")
    head = "view  all     off obj  on obj   objects"
    if a.clean:
        head += "  | vs clean  off obj  on obj  | reference noise"
    print(head)
    sums = []
    for k, frame in enumerate(frames):
        ref = _image(scene / frame["file_path"])
        render = _image(a.train / "test" / f"{k:03d}.png")
        mask = _read(scene / "gt" / "mask" / Path(frame["file_path"]).name, cv2.IMREAD_UNCHANGED) > 0
        err = ((render - ref) ** 2).mean(-1)
        row = [err.mean(), err[~mask].mean(), err[mask].mean()]
        line = f"{k:4d}  {_db(row[0]):6.2f}  {_db(row[1]):6.2f}  {_db(row[2]):6.2f}  {100 * mask.mean():6.1f} %"
        if a.clean:
            clean = _image(a.clean / frame["file_path"])
            err_c = ((render - clean) ** 2).mean(-1)
            row += [err_c.mean(), err_c[~mask].mean(), err_c[mask].mean(), ((ref - clean) ** 2).mean()]
            line += "  | " + "  ".join(f"{_db(x):6.2f}" for x in row[3:6]) + f"  | {_db(row[6]):6.2f}"
        sums.append(row)
        print(line)
    mean = np.mean(sums, axis=0)
    print("all   " + "  ".join(f"{_db(x):6.2f}" for x in mean[:3]) + "   (PSNR of the mean squared error)"
          + ("\n      vs clean " + "  ".join(f"{_db(x):6.2f}" for x in mean[3:6]) + f", reference noise {_db(mean[6]):.2f}"
             if a.clean else ""))


if __name__ == "__main__":
    main()
