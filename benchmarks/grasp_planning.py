"""Time of planning 1000 grasps on a 516 x 386 depth image, part by part (inpainting, antipodal
sampling, jaw contacts, robust force closure of all candidates, the Warp collision check of all
candidates, robust Ferrari-Canny and gravity resistance of the best 10).

    python benchmarks/grasp_planning.py outputs/dexnerf/scene [--depth sensor/gt_depth.npy] [--runs 5]

Reads a scene stage's sensor view (depth and camera.json). The first run compiles (or loads)
the Warp kernels and is not counted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--depth", default="sensor/gt_depth.npy")
    ap.add_argument("--candidates", type=int, default=1000)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    from pipeline.cameras import Camera
    from pipeline.grasp.planner import plan_grasps

    folder = Path(args.scene)
    depth = np.load(folder / args.depth)
    camera = Camera.from_json(json.loads((folder / "sensor" / "camera.json").read_text()))
    plan_grasps(depth, camera, args.candidates, np.random.default_rng(0), device=args.device)
    totals, parts = [], []
    for run in range(args.runs):
        timings: dict[str, float] = {}
        t = time.perf_counter()
        planned = plan_grasps(depth, camera, args.candidates, np.random.default_rng(run), device=args.device,
                              timings=timings)
        totals.append(time.perf_counter() - t)
        parts.append(timings)
    k = int(np.argsort(totals)[len(totals) // 2])
    print(f"{depth.shape[1]} x {depth.shape[0]} depth, {len(planned)} candidates, "
          f"{int((~planned.colliding).sum())} collision-free; median of {args.runs}: {totals[k]:.3f} s "
          f"(min {min(totals):.3f}, max {max(totals):.3f})")
    for name, seconds in parts[k].items():
        print(f"  {name:22s} {1000 * seconds:7.1f} ms")


if __name__ == "__main__":
    main()
