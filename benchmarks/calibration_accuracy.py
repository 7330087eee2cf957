"""Pose and focal-length accuracy of `calibrate` on the default scene (the root stages.toml's:
the glassware clutter under the light array, 48 hemisphere views, 4 spp), against its truth.

    python benchmarks/calibration_accuracy.py [--width 320 --height 240]

Calibrates five ways: method aruco and aruco_features with the scene's focal length kept, then
aruco_features with the focal length started 10 % long and 10 % short and refined, and with
the principal point refined too. Prints each one's views, pose errors, focal error and time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

STAGES = """
[pipeline]
name = "acc"
device = "cpu"

[stages.scene]
kind = "scene"
layout = "clutter"
lights = "array"
light_grid = 5
spp = 4
[stages.scene.sensor]
enabled = false
[stages.scene.cameras]
rig = "hemisphere"
width = {w}
height = {h}

[stages.aruco]
kind = "calibrate"
inputs = ["scene"]
method = "aruco"
refine_focal = false

[stages.aruco_features]
kind = "calibrate"
inputs = ["scene"]
refine_focal = false

[stages.focal_10pc_long]
kind = "calibrate"
inputs = ["scene"]
focal_scale = 1.1

[stages.focal_10pc_short]
kind = "calibrate"
inputs = ["scene"]
focal_scale = 0.9

[stages.focal_and_centre]
kind = "calibrate"
inputs = ["scene"]
focal_scale = 1.1
refine_principal_point = true
"""
NAMES = ("aruco", "aruco_features", "focal_10pc_long", "focal_10pc_short", "focal_and_centre")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="calib-acc-"))
    (root / "stages.toml").write_text(STAGES.format(w=args.width, h=args.height))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", "pipeline", "run", "--rerun", "off", "--only", "scene"], cwd=root,
                          env=env, capture_output=True, text=True)
    if proc.returncode:
        sys.exit(proc.stderr)
    print(f"{args.width}x{args.height}, 48 views")
    for name in NAMES:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "pipeline", "run", "--rerun", "off", "--only", name], cwd=root,
                              env=env, capture_output=True, text=True)
        if proc.returncode:
            sys.exit(proc.stderr)
        seconds = time.perf_counter() - t0
        m = json.loads((root / "outputs" / "acc" / name / "metrics.json").read_text())
        print(f"{name:18s} views used {m['views']:2d} (rejected {m['rejected']:2d})  RMS {m['overall_rms_px']:.3f} px  "
              f"rotation median {m['rotation_error_deg_median']:.3f} deg (max {m['rotation_error_deg_max']:.3f})  "
              f"translation median {m['translation_error_mm_median']:.2f} mm (max {m['translation_error_mm_max']:.2f})  "
              f"focal error {m['focal_error_percent']:.3f} %  {seconds:.0f} s")


if __name__ == "__main__":
    main()
