"""The trained field's density along vertical lines: how far above a surface the density stays
over the depth threshold m, which is how much the threshold depth inflates an object (its top
reads too high, its sides too wide by as much).

    python benchmarks/density_profile.py outputs/dexnerf/train/model.npz [--top 0.03] -- 0.05,0.05 -0.024,0

Each X,Y (metres, world) prints sigma (per metre) every millimetre from the box's floor up to
`--top` above it, and the highest point whose sigma exceeds m (15 per metre unless --threshold).
(The points go after `--`, so that a negative X is not taken for an option.)
Needs only numpy and taichi.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("points", nargs="+", help="X,Y in metres")
    ap.add_argument("--top", type=float, default=0.03, help="metres above the box's floor to go")
    ap.add_argument("--step", type=float, default=0.0005, help="metres between samples")
    ap.add_argument("--threshold", type=float, default=15.0, help="m, per metre")
    args = ap.parse_args()
    import taichi as ti

    ti.init(arch=ti.cpu, log_level=ti.ERROR)
    from kernels.nerf.depth import density_raw
    from pipeline.nerf.depth_renderer import DensityModel, _nd as nd

    @ti.kernel
    def along(table: ti.types.ndarray(), resolution: ti.types.ndarray(), w1: ti.types.ndarray(),
              w2: ti.types.ndarray(), us: ti.types.ndarray(), out: ti.types.ndarray(), features: ti.template(),
              hidden: ti.template()):
        for i in range(us.shape[0]):
            out[i] = density_raw(ti.math.vec3(us[i, 0], us[i, 1], us[i, 2]), table, resolution, w1, w2, features,
                                 hidden)

    model = DensityModel.load(args.model)
    fc, mpu = model.field, model.metres_per_unit
    box = model.box * mpu
    weights = (nd(model.table), nd(fc.resolutions().astype(np.int32), ti.i32), nd(model.density_w1),
               nd(np.ascontiguousarray(model.density_w2[:1])))
    print(f"box (m): {box.round(3).tolist()}")
    for spec in args.points:
        x, y = (float(v) for v in spec.split(","))
        z = np.arange(box[0, 2], min(box[1, 2], box[0, 2] + args.top), args.step)
        pts = np.stack([np.full_like(z, x), np.full_like(z, y), z], 1)
        us = ((pts - box[0]) / (box[1] - box[0])).astype(np.float32)
        out = ti.ndarray(ti.f32, shape=len(z))
        along(*weights, nd(us), out, fc.features, fc.hidden)
        sigma = np.exp(out.to_numpy()) / mpu
        over = np.nonzero(sigma > args.threshold)[0]
        top = f"{z[over[-1]] * 1000:.1f} mm" if len(over) else "none"
        every = max(1, int(round(0.001 / args.step)))
        print(f"({x}, {y}): highest sigma over {args.threshold:g}/m at {top}; z mm:sigma")
        print("  " + " ".join(f"{zz * 1000:.0f}:{s:.0f}" for zz, s in zip(z[::every], sigma[::every])))


if __name__ == "__main__":
    main()
