"""Early stop against lifts: where each early-stop criterion would have stopped a training, and
what the grasps planned on the threshold depth of that checkpoint lift.

The train stage's early stop (`early_stop_every`) renders the threshold depth of a camera
straight down on the scene box (pipeline/nerf/convergence.py) every N steps and stops once the
share of its pixels that moved by more than a tolerance stays under `early_stop_change` at two
checks in a row. This replays those checks on a training's checkpoints, for several tolerances
and shares at once, and reads the lifts of every checkpoint an execute stage tried.

    python benchmarks/early_stop_calibration.py outputs/estop/train \
        [--execute outputs/estop/execute@checkpoint=*]

The train folder needs checkpoints/model_NNNNN.npz at even steps (the check interval is their
spacing); each execute folder names its checkpoint in its own name (`@checkpoint=N`).
"""

from __future__ import annotations

import argparse
import glob
import json
import re
from pathlib import Path

import numpy as np

TOLERANCES_MM = (2.0, 5.0, 10.0)
SHARES = (0.01, 0.02, 0.03, 0.05, 0.1)


def series(train: Path, tolerances_mm: tuple[float, ...]) -> dict[float, list[tuple[int, float]]]:
    """Per tolerance, (step, share of the overhead view's pixels changed since the previous
    checkpoint); each checkpoint's depth rendered once."""
    from pipeline.nerf.convergence import DepthConvergence, changed_share

    files = sorted((train / "checkpoints").glob("model_*.npz"))
    if len(files) < 3:
        raise SystemExit(f"early_stop_calibration: {train}/checkpoints holds {len(files)} checkpoints; at least 3 needed")
    checker, depths = None, []
    for f in files:
        with np.load(f) as state:
            state = dict(state)
        if checker is None:
            checker = DepthConvergence(state["box"])
            metres = float(json.loads(str(state["config"])).get("metres_per_unit", 1.0))
        checker.check(state)
        depths.append((int(re.search(r"(\d+)", f.stem).group(1)), checker.previous))
    return {tol: [(step, changed_share(before, after, tol / 1000 / metres))
                  for (_, before), (step, after) in zip(depths, depths[1:])] for tol in tolerances_mm}


def stop_step(points: list[tuple[int, float]], share: float, settled: int = 2) -> int | None:
    """The first step after `settled` checks in a row at most `share` (as the train stage stops)."""
    run = 0
    for step, s in points:
        run = run + 1 if s <= share else 0
        if run >= settled:
            return step
    return None


def lifts(pattern: str | None) -> dict[int, str]:
    found = {}
    for d in glob.glob(pattern) if pattern else []:
        m = re.search(r"checkpoint=(\d+)", d)
        f = Path(d) / "metrics.json"
        if m and f.is_file():
            outcomes = json.loads(f.read_text())["outcomes"]
            found[int(m.group(1))] = ", ".join(f"{o['lifted']}/{sum(o.values())}" for o in outcomes.values())
    return found


def main() -> None:
    import taichi as ti

    ap = argparse.ArgumentParser()
    ap.add_argument("train")
    ap.add_argument("--execute", help="glob of execute stage folders, one per checkpoint")
    args = ap.parse_args()
    ti.init(arch=ti.cpu, offline_cache=True, log_level=ti.ERROR)
    train = Path(args.train)
    tried = lifts(args.execute)
    metrics = train / "metrics.json"
    total = json.loads(metrics.read_text())["iterations"] if metrics.is_file() else None
    print("share of the overhead view's pixels moved since the previous checkpoint")
    table = series(train, TOLERANCES_MM)
    steps = [s for s, _ in table[TOLERANCES_MM[0]]]
    print("step   " + "  ".join(f"> {t:g} mm" for t in TOLERANCES_MM) + "  lifts")
    for i, step in enumerate(steps):
        print(f"{step:5d}  " + "  ".join(f"{table[t][i][1]:7.3f}" for t in TOLERANCES_MM) + f"  {tried.get(step, '')}")
    print("\nwhere each criterion stops (two checks in a row at most the share); lifts of the nearest tried checkpoint at or after it")
    for tol in TOLERANCES_MM:
        for share in SHARES:
            step = stop_step(table[tol], share)
            later = [s for s in sorted(tried) if step is not None and s >= step]
            got = tried[later[0]] if later else ""
            saved = f", {1 - step / total:.0%} of the steps saved" if step and total else ""
            print(f"  > {tol:g} mm at most {share:.0%}: {step if step else 'never'}{saved}  {got}")


if __name__ == "__main__":
    main()
