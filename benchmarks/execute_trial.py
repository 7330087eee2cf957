"""Wall time of one grasp trial of the execute stage on one core: IK of the path, a fresh world,
settle, approach, close, lift and hold (4.85 s of simulated time for a lifted grasp).

    python benchmarks/execute_trial.py [--trials 10] [--scene outputs/dexnerf/scene --grasps outputs/dexnerf/grasp_truth/grasps.json]

By default the world is one glass cylinder (36 mm, 80 mm tall) grasped through its centre; with
--scene and --grasps, the best grasps of a pipeline run in its scene (the default clutter of four
glasses: about 120 convex pieces). The process is pinned to one core.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--scene", help="a scene stage's artifact folder")
    ap.add_argument("--grasps", help="a grasp stage's grasps.json")
    args = ap.parse_args()
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

    from pipeline.robots.yumi.urdf import write_urdf
    from pipeline.scenes.objects import revolve
    from pipeline.sim.ik import IkSolver
    from pipeline.sim.trial import Grasp, nearest_object, run_trial
    from pipeline.sim.world import SimConfig, load_scene, robot_base_pose, write_scene

    tmp = Path(tempfile.mkdtemp())
    if args.scene:
        gt = Path(args.scene) / "gt"
        rows = json.loads(Path(args.grasps).read_text())["grasps"]
        grasps = [(Grasp(np.array(g["centre"]), np.array(g["closing_axis"]), np.array(g["approach"])),
                   np.array(g["contacts"])) for g in rows if g["collision_free"]][:args.trials]
    else:
        pose = np.eye(4)
        pose[:2, 3] = (0.05, 0.02)
        cylinder = revolve([(0, 0), (0.018, 0), (0.018, 0.08), (0.016, 0.08), (0.016, 0.004), (0, 0.004)])
        write_scene(tmp / "gt", [("cylinder", cylinder, pose, 0.1)])
        gt = tmp / "gt"
        g = Grasp(np.array([0.05, 0.02, 0.05]), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, -1.0]))
        grasps = [(g, g.centre + np.outer([-1, 1], g.closing) * 0.018)] * args.trials
    objects, table_friction = load_scene(gt, tmp / "decomposed")
    sim = SimConfig()
    urdf = write_urdf(tmp / "yumi.urdf")
    ik = IkSolver(urdf, robot_base_pose(sim))
    walls, outcomes = [], []
    for seed, (g, contacts) in enumerate(grasps):
        t = time.perf_counter()
        r = run_trial(objects, table_friction, urdf, sim, ik, g, nearest_object(objects, contacts), seed)
        walls.append(time.perf_counter() - t)
        outcomes.append(r.outcome)
        print(f"trial {seed}: {r.outcome:11s} {walls[-1]:.2f} s wall, {r.sim_seconds:.2f} s simulated", flush=True)
    walls = np.array(walls)
    print(f"{len(walls)} trials on one core: mean {walls.mean():.2f} s, max {walls.max():.2f} s; "
          f"{outcomes.count('lifted')} lifted")


if __name__ == "__main__":
    main()
