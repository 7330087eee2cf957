"""Pose and focal-length accuracy of `calibrate` (method aruco) on a synthetic scene.

    python benchmarks/calibration_accuracy.py [--width 640 --height 480]

Renders the default glassware clutter on the board from 48 hemisphere views, then calibrates
three ways: nominal intrinsics kept, focal length started 3 % off and refined, and focal plus
principal point refined. Prints pose errors against the scene's ground truth.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

STAGES = """
[pipeline]
name = "acc"
device = "cpu"

[stages.scene]
kind = "scene"
[stages.scene.sensor]
enabled = false
[stages.scene.cameras]
width = {w}
height = {h}

[stages.known_focal]
kind = "calibrate"
inputs = ["scene"]
refine_focal = false

[stages.focal_3pc_off]
kind = "calibrate"
inputs = ["scene"]
focal_scale = 1.03

[stages.focal_and_centre]
kind = "calibrate"
inputs = ["scene"]
focal_scale = 1.03
refine_principal_point = true
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="calib-acc-"))
    (root / "stages.toml").write_text(STAGES.format(w=args.width, h=args.height))
    proc = subprocess.run([sys.executable, "-m", "pipeline", "run", "--rerun", "off"], cwd=root,
                          env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True, text=True)
    if proc.returncode:
        sys.exit(proc.stderr)
    print(f"{args.width}x{args.height}, 48 views")
    for name in ("known_focal", "focal_3pc_off", "focal_and_centre"):
        m = json.loads((root / "outputs" / "acc" / name / "metrics.json").read_text())
        print(f"{name:18s} views used {m['views']:2d} (rejected {m['rejected']:2d})  RMS {m['overall_rms_px']:.3f} px  "
              f"rotation median {m['rotation_error_deg_median']:.3f} deg (max {m['rotation_error_deg_max']:.3f})  "
              f"translation median {m['translation_error_mm_median']:.2f} mm (max {m['translation_error_mm_max']:.2f})  "
              f"focal error {m['focal_error_percent']:.3f} %")


if __name__ == "__main__":
    main()
