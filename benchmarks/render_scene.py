"""Render time of the default scene: 50 views of 200 x 150 at 4 samples per pixel.

    python benchmarks/render_scene.py [--repeats 3] [--device cpu|cuda]

Runs the scene kind with its own defaults (the glassware clutter, 5 x 5 lights) except for 50 views
(rings of 16, 16, 12 and 6 cameras) all at 4 spp (test views too), `--repeats` times with --force, and prints the median
of the stage's "render views" time (path tracing, ground truth and writing each view) and of
the whole stage. The first run also pays for compiling the Warp kernels once (cached after).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

STAGES = """
[pipeline]
name = "bench"
device = "{device}"

[stages.scene]
kind = "scene"
test_spp = 4

[stages.scene.cameras]
per_ring = [16, 16, 12, 6]
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="render-bench-"))
    (root / "stages.toml").write_text(STAGES.format(device=args.device))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    renders, stages = [], []
    for i in range(args.repeats):
        t = time.perf_counter()
        cmd = [sys.executable, "-m", "pipeline", "run", "--rerun", "off"] + (["--force", "scene"] if i else [])
        proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
        if proc.returncode:
            sys.exit(proc.stderr)
        stages.append(time.perf_counter() - t)
        man = json.loads((root / "outputs" / "bench" / "scene" / ".pipeline.json").read_text())
        renders.append(man["timings"]["render views"])
        print(f"run {i}: render views {renders[-1]:.1f} s, whole `pipeline run` {stages[-1]:.1f} s", flush=True)
    metrics = json.loads((root / "outputs" / "bench" / "scene" / "metrics.json").read_text())
    print(f"{metrics['views']} views of {metrics['width']}x{metrics['height']} at {metrics['spp']} spp on "
          f"{metrics['device']} ({os.cpu_count()} cores): median render {statistics.median(renders):.1f} s "
          f"({statistics.median(renders) / metrics['views']:.2f} s/view), median stage {statistics.median(stages):.1f} s")
    print(f"contact sheet: {root / 'outputs' / 'bench' / 'scene' / 'contact_sheet.png'}")


if __name__ == "__main__":
    main()
