"""No-op `pipeline run` over a fresh 8-stage graph whose artifacts total 1 GB.

    python benchmarks/noop_run.py [--total-mb 1024] [--repeats 15] [--keep DIR]

Builds a throwaway project (8 stages in a diamond-shaped graph, each writing total/8 MB),
runs it once from a cold cache, then times repeated `pipeline run` and `pipeline status`
subprocesses with nothing to do, and prints the medians. The target is under 1 s.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

BLOB = '''
"""Benchmark kind: writes `mb` megabytes in a few files."""
from dataclasses import dataclass

import numpy as np


@dataclass
class Params:
    mb: int = 128
    """Megabytes to write."""


def run(ctx, p):
    rng = ctx.rng()
    for i in range(4):
        data = rng.integers(0, 255, size=(p.mb << 20) // 4, dtype=np.uint8)
        (ctx.out / f"part{i}.bin").write_bytes(data.tobytes())
'''

STAGES = """
[pipeline]
name = "bench"

[stages.s1]
kind = "benchkinds.blob"
mb = {mb}
[stages.s2]
kind = "benchkinds.blob"
inputs = ["s1"]
mb = {mb}
[stages.s3]
kind = "benchkinds.blob"
inputs = ["s1"]
mb = {mb}
[stages.s4]
kind = "benchkinds.blob"
inputs = ["s2", "s3"]
mb = {mb}
[stages.s5]
kind = "benchkinds.blob"
inputs = ["s4"]
mb = {mb}
[stages.s6]
kind = "benchkinds.blob"
inputs = ["s4"]
mb = {mb}
[stages.s7]
kind = "benchkinds.blob"
inputs = ["s5", "s6"]
mb = {mb}
[stages.s8]
kind = "benchkinds.blob"
inputs = ["s7"]
mb = {mb}
"""


def timed(cmd: list[str], cwd: Path, env: dict) -> float:
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--total-mb", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--keep", type=Path, help="build the project here and keep it")
    args = ap.parse_args()

    root = args.keep or Path(tempfile.mkdtemp(prefix="pipeline-bench-"))
    root.mkdir(parents=True, exist_ok=True)
    (root / "benchkinds").mkdir(exist_ok=True)
    (root / "benchkinds" / "__init__.py").write_text("")
    (root / "benchkinds" / "blob.py").write_text(BLOB)
    (root / "stages.toml").write_text(STAGES.format(mb=args.total_mb // 8))
    env = dict(os.environ, PYTHONPATH=f"{root}{os.pathsep}{REPO}")
    pipeline = [sys.executable, "-m", "pipeline"]
    try:
        cold = timed(pipeline + ["run", "--rerun", "off"], root, env)
        size = sum(p.stat().st_size for p in (root / "outputs" / "objects").rglob("*") if p.is_file())
        runs = [timed(pipeline + ["run", "--rerun", "off"], root, env) for _ in range(args.repeats)]
        status = [timed(pipeline + ["status"], root, env) for _ in range(args.repeats)]
        python = [timed([sys.executable, "-c", "pass"], root, env) for _ in range(args.repeats)]
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    print(f"artifacts: {size / 2**30:.2f} GiB in 8 stages; cold run {cold:.1f} s")
    print(f"no-op `pipeline run`:    median {statistics.median(runs):.3f} s "
          f"(min {min(runs):.3f}, max {max(runs):.3f}, n={len(runs)})")
    print(f"`pipeline status`:       median {statistics.median(status):.3f} s")
    print(f"bare interpreter start:  median {statistics.median(python):.3f} s")


if __name__ == "__main__":
    main()
