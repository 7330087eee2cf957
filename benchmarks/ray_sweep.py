"""The same small sweep through the local executor and through Ray (`--executor ray`) on a
local Ray instance: wall time, and the overhead per task from a sweep of stages that do nothing.

    python benchmarks/ray_sweep.py [--instances 8] [--seconds 1.0] [--cpus 2]

Each stage instance of the sweep busy-loops one core for --seconds (a stand-in for a CPU stage)
and writes one file; a `gather` stage reads them all. Runs in a throwaway folder.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import shutil
import sys
import tempfile
import textwrap
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

BUSY = '''
import time
from dataclasses import dataclass


@dataclass
class Params:
    seconds: float = 1.0
    """Busy-loop time."""
    index: int = 0
    """The sweep's axis."""


def run(ctx, p):
    end, n = time.perf_counter() + p.seconds, 0
    while time.perf_counter() < end:
        n += 1
    (ctx.out / "value.txt").write_text(str(p.index))
'''

GATHER = '''
from dataclasses import dataclass


@dataclass
class Params:
    pass


def run(ctx, p):
    total = sum(int((a.path / "value.txt").read_text()) for a in ctx.inputs("sweep"))
    (ctx.out / "total.txt").write_text(str(total))
'''


def stages(instances: int, seconds: float) -> str:
    return textwrap.dedent(f"""
        [pipeline]
        name = "bench"

        [stages.sweep]
        kind = "kinds.busy"
        seconds = {seconds}
        matrix = {{ index = {list(range(instances))} }}

        [stages.gather]
        kind = "kinds.gather"
        inputs = ["sweep"]
        """)


def timed_run(root: Path, *args: str) -> float:
    from pipeline.engine import cli

    shutil.rmtree(root / "outputs", ignore_errors=True)
    cwd = os.getcwd()
    os.chdir(root)
    err = io.StringIO()
    try:
        t = time.perf_counter()
        with contextlib.redirect_stderr(err):
            code = cli.main(["run", "--rerun", "off", *args])
        seconds = time.perf_counter() - t
    finally:
        os.chdir(cwd)
    if code != 0:
        raise SystemExit(f"run {' '.join(args)} failed:\n{err.getvalue()}")
    return seconds


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--instances", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--cpus", type=int, default=2)
    args = ap.parse_args()
    import ray

    root = Path(tempfile.mkdtemp(prefix="ray_sweep_"))
    (root / "kinds").mkdir()
    (root / "kinds" / "__init__.py").write_text("")
    (root / "kinds" / "busy.py").write_text(BUSY)
    (root / "kinds" / "gather.py").write_text(GATHER)
    sys.path.insert(0, str(root))
    t = time.perf_counter()
    ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
    ray_start = time.perf_counter() - t
    rows = []
    try:
        for label, seconds in (("work", args.seconds), ("no work", 0.0)):
            (root / "stages.toml").write_text(stages(args.instances, seconds))
            local = timed_run(root)
            cold = timed_run(root, "--executor", "ray")  # the first starts Ray's workers and imports
            on_ray = timed_run(root, "--executor", "ray")
            rows.append((label, seconds, local, cold, on_ray))
    finally:
        ray.shutdown()
        shutil.rmtree(root, ignore_errors=True)
    n = args.instances + 1
    print(f"{args.instances} sweep instances + 1 gather on {args.cpus} Ray CPUs ({os.cpu_count()} cores here); "
          f"ray.init {ray_start:.2f} s, not counted below")
    print("| stages | work per sweep stage | local | Ray, first run (workers start) | Ray, next run | Ray / local |")
    print("|---|---|---|---|---|---|")
    for label, seconds, local, cold, on_ray in rows:
        print(f"| {n} ({label}) | {seconds:g} s | {local:.2f} s | {cold:.2f} s | {on_ray:.2f} s | "
              f"{on_ray / local:.2f} |")
    _, _, local, cold, on_ray = rows[-1]
    print(f"overhead per task (the no-work sweep): Ray {1000 * on_ray / n:.1f} ms a stage ({1000 * cold / n:.0f} ms "
          f"on the first run), local {1000 * local / n:.1f} ms a stage")


if __name__ == "__main__":
    main()
