"""Time one depth image of a trained NeRF (all three methods, one fused kernel) and score it
against the scene's truth: the first run (compile, or Taichi's offline cache), then the kernel
alone, the threshold-only kernel (each ray stops at its first crossing) and the whole render
with the copy back. Needs only numpy and taichi.

    python benchmarks/depth_render.py outputs/dexnerf/train/model.npz [--scene outputs/dexnerf/scene]
        [--arch cpu|cuda] [--repeats 20] [--threshold 15]

benchmarks/gpu.py calls `time_depth` on the model it has just trained.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def num(x: float | None, spec: str = ".3f") -> str:
    """A score for a printed table: '-' where it is None (no pixel to score)."""
    return "-" if x is None else format(x, spec)


def time_depth(model, camera, truth: dict | None = None, repeats: int = 20, threshold: float = 15.0) -> dict:
    """Print and return the timings (seconds) and, with `truth` ({'first', 'opaque'}), the scores."""
    import taichi as ti

    from pipeline.nerf.depth_errors import depth_errors
    from pipeline.nerf.depth_renderer import DepthConfig, DepthRenderer

    t = time.perf_counter()
    renderer = DepthRenderer(model, DepthConfig(threshold=threshold))
    ti.sync()
    grid = time.perf_counter() - t
    t = time.perf_counter()
    out = renderer.render(camera)
    first = time.perf_counter() - t
    buffer = ti.ndarray(ti.f32, shape=(4, camera.width * camera.height))
    renderer.launch(camera, buffer, threshold_only=True)  # compiled before it is timed
    kernel, only, whole = [], [], []
    for _ in range(repeats):
        for times, threshold_only in ((kernel, False), (only, True)):
            ti.sync()
            t = time.perf_counter()
            renderer.launch(camera, buffer, threshold_only)
            ti.sync()
            times.append(time.perf_counter() - t)
        t = time.perf_counter()
        out = renderer.render(camera)
        whole.append(time.perf_counter() - t)
    only_out = renderer.render(camera, threshold_only=True)["threshold"]
    holes_differ = int(np.sum(np.isnan(only_out) != np.isnan(out["threshold"])))
    both = ~np.isnan(only_out) & ~np.isnan(out["threshold"])
    moved = np.abs(only_out[both] - out["threshold"][both])
    same = holes_differ == 0 and float(moved.max(initial=0.0)) < 1e-6
    differ = "" if same else (f": {holes_differ} pixels a hole in one only, {int(np.sum(moved >= 1e-6))} moved, "
                              f"by up to {1000 * float(moved.max(initial=0.0)):.2f} mm")
    res = {"occupancy_grid_s": grid, "first_render_s": first, "kernel_s_median": float(np.median(kernel)),
           "kernel_s_min": float(np.min(kernel)), "threshold_only_s_median": float(np.median(only)),
           "threshold_only_s_min": float(np.min(only)), "render_s_median": float(np.median(whole)),
           "occupied_fraction": renderer.occupied_fraction}
    print(f"depth {camera.width} x {camera.height} (m = {threshold:g}/m, step {renderer.cfg.step * 1000:g} mm) on "
          f"{ti.lang.impl.current_cfg().arch}: occupancy grid {grid:.3f} s ({renderer.occupied_fraction:.3f} "
          f"occupied), first render {first:.2f} s, kernel (all three depths) {1000 * res['kernel_s_median']:.2f} ms "
          f"median ({1000 * res['kernel_s_min']:.2f} min), threshold only "
          f"{1000 * res['threshold_only_s_median']:.2f} ms ({1000 * res['threshold_only_s_min']:.2f} min; "
          f"{'the same' if same else 'NOT the same'} threshold depth{differ}), all three with the copy back "
          f"{1000 * res['render_s_median']:.2f} ms", flush=True)
    if truth is not None:
        for method in ("vanilla", "threshold", "median"):
            e = depth_errors(out[method], truth["first"], truth["opaque"])
            res[method] = e
            print(f"  {method:9s} transparent: MAE {num(e['mean_abs_error_mm_transparent'], '7.1f')} mm, median "
                  f"{num(e['median_abs_error_mm_transparent'], '6.1f')} mm, holes "
                  f"{num(e['hole_fraction_transparent'])}, see-through {num(e['see_through_fraction_transparent'])}, "
                  f"false surfaces {num(e['false_surface_fraction_transparent'])} | all: median "
                  f"{num(e['median_abs_error_mm_all'], '.2f')} mm", flush=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--scene", help="a scene stage's folder: its sensor camera and truth")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threshold", type=float, default=15.0)
    args = ap.parse_args()
    import taichi as ti

    ti.init(arch=getattr(ti, args.arch), offline_cache=True, log_level=ti.ERROR)
    from pipeline.cameras import Camera, phoxi_s
    from pipeline.nerf.depth_renderer import DensityModel

    camera, truth = phoxi_s(), None
    if args.scene:
        sensor = Path(args.scene) / "sensor"
        camera = Camera.from_json(json.loads((sensor / "camera.json").read_text()))
        truth = {"first": np.load(sensor / "gt_depth.npy"), "opaque": np.load(sensor / "gt_depth_opaque.npy")}
    time_depth(DensityModel.load(args.model), camera, truth, args.repeats, args.threshold)


if __name__ == "__main__":
    main()
