"""First-run (cold cache) and warm-start time of every training kernel on the CPU.

    python benchmarks/train_compile_time.py .gpudata/scene.npz

Runs Taichi with an empty offline cache in a fresh folder: builds the trainer, takes one
training step, refreshes the occupancy grid and renders one small view, which between them
launch every kernel of training; then does the same again with the cache filled.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

CHILD = r"""
import sys, time
import numpy as np
import taichi as ti
ti.init(arch=ti.cpu, offline_cache=True, offline_cache_file_path=sys.argv[2], log_level=ti.ERROR)
sys.path.insert(0, sys.argv[3])
from pipeline.nerf.field import FieldConfig
from pipeline.nerf.trainer import TrainConfig, Trainer, Views
d = np.load(sys.argv[1])
train = Views(d["train_images"][:4].astype(np.float32) / 255, d["train_c2w"][:4], d["train_intrinsics"][:4])
t = time.perf_counter()
tr = Trainer(FieldConfig(), TrainConfig(target_samples=4096), train, d["aabb"])
tr.step()
tr.update_occupancy()
tr.render_view(d["test_c2w"][0], d["test_intrinsics"][0] / 8, 40, 30)
ti.sync()
print(f"{time.perf_counter() - t:.1f}")
"""


def main() -> None:
    data = sys.argv[1]
    cache = tempfile.mkdtemp(prefix="ti-cache-")
    times = []
    for label in ("cold cache", "warm cache"):
        out = subprocess.run([sys.executable, "-c", CHILD, data, cache, str(REPO)], capture_output=True, text=True)
        if out.returncode:
            sys.exit(out.stderr)
        times.append(float(out.stdout.strip().splitlines()[-1]))
        print(f"{label}: {times[-1]:.1f} s to build, step, update occupancy and render once")


if __name__ == "__main__":
    main()
