"""How far off a view's pose may start and still be fitted to a trained field with the field
frozen (Trainer.align_views, the test-time alignment): a field trained on a packed dataset's
true poses (benchmarks/pack_dataset.py; the train stage's defaults, refine_poses on), then its
held-out views turned by DEG degrees about random axes and moved by CM centimetres, for each
pair of --levels, and aligned with each (steps, lr) of --runs. Prints each run's pose errors
against the truth and the held-out PSNR it reaches, as JSON lines. The question it answers: can
a view that calibration could only guess be placed by the field instead? Needs numpy and taichi
only, so that it runs on the GPU machine too.

    python benchmarks/alignment_basin.py .gpudata/l2.npz.xz [--arch cuda] [--levels 1,1 2,2.5 3,4]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from pack_dataset import load  # noqa: E402
from pose_refinement import rotation, stage_settings, summary  # noqa: E402


def turned(c2w: np.ndarray, deg: float, cm: float, rng) -> np.ndarray:
    """Each pose turned by exactly `deg` about a random axis through its centre and moved by
    exactly `cm` in a random direction."""
    n = len(c2w)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    shift = rng.normal(size=(n, 3))
    shift *= cm / 100 / np.linalg.norm(shift, axis=1, keepdims=True)
    out = c2w.copy()
    out[:, :3, :3] = rotation(axes * np.radians(deg)) @ c2w[:, :3, :3]
    out[:, :3, 3] += shift
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("pack")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--iterations", type=int, default=5000)
    ap.add_argument("--levels", nargs="+", default=["1,1", "2,2.5", "3,4"], help="DEG,CM pairs")
    ap.add_argument("--runs", nargs="+", default=["300,3e-4", "1000,1e-3"], help="STEPS,LR pairs")
    args = ap.parse_args()
    import taichi as ti

    ti.init(arch=getattr(ti, args.arch), offline_cache=True, log_level=ti.ERROR, random_seed=0)
    from pipeline.nerf.evaluation import psnr
    from pipeline.nerf.trainer import Trainer, Views

    d = load(args.pack)
    field, cfg = stage_settings(d["aabb"], args.iterations, 0, refine_poses=True)
    views = Views(d["train_images"].astype(np.float32) / 255, d["train_c2w"].astype(np.float32),
                  d["train_intrinsics"].astype(np.float32))
    trainer = Trainer(field, cfg, views, d["aabb"])
    for _ in range(args.iterations):
        trainer.step(want_loss=False)
    test = d["test_images"].astype(np.float32) / 255
    test_c2w = d["test_c2w"].astype(np.float64)
    test_intr = d["test_intrinsics"].astype(np.float32)

    def mean_psnr(c2w, intr):
        return float(np.mean([psnr(trainer.render_view(c2w[k], intr[k], test.shape[2], test.shape[1])[0], test[k])
                              for k in range(len(test))]))

    print(json.dumps({"pack": args.pack, "psnr_true_test_poses": round(mean_psnr(test_c2w, test_intr), 2)}), flush=True)
    rng = np.random.default_rng(5)
    for level in args.levels:
        deg, cm = (float(v) for v in level.split(","))
        start = turned(test_c2w, deg, cm, rng)
        for run in args.runs:
            steps, lr = int(run.split(",")[0]), float(run.split(",")[1])
            t0 = time.perf_counter()
            fitted, fitted_intr = trainer.align_views(Views(test, start.astype(np.float32), test_intr), steps, lr)
            s = summary(fitted, test_c2w)
            print(json.dumps({"deg": deg, "cm": cm, "steps": steps, "lr": lr,
                              **{k: round(v, 3) for k, v in s.items()},
                              "psnr": round(mean_psnr(fitted, fitted_intr), 2),
                              "seconds": round(time.perf_counter() - t0, 1)}), flush=True)


if __name__ == "__main__":
    main()
