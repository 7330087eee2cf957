"""The YuMi executes planned grasps in pybullet, each from a freshly built world of the scene's true
geometry, and every trial ends lifted, slipped, missed, collided or unreachable (see
pipeline/sim/trial.py for the sequence and the criteria).

Inputs: the scene stage (for gt/scene.json: meshes, poses, masses, friction, convex hulls) and one
or more grasp stages, each a method judged by what the robot does with its grasps. Writes
trials.json (one record per trial), summary.json (success rate per method and per object),
metrics.json and robot/yumi.urdf (the robot the trials ran with). In Rerun: the robot, the
objects and the gripper over simulated time, the trials one after another on the `sim_time`
timeline (`trial` numbers them).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import zlib
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np

from pipeline.engine.artifacts import Artifact, Outputs, read_json
from pipeline.engine.errors import UserError
from pipeline.engine.params import NonNegativeInt, ParamError, PositiveInt, Range
from pipeline.sim.ik import IkConfig
from pipeline.sim.replay import TrialFrames, TrialViewer
from pipeline.sim.trial import OUTCOMES, TrialConfig
from pipeline.sim.world import SimConfig


@dataclass
class Params:
    top: NonNegativeInt = 10
    """Grasps executed per method: its best `top` in rank order (0: all)."""
    collision_free_only: bool = True
    """Execute only the grasps the planner found collision-free (a robot would not try the rest)."""
    repeats: Annotated[int, Range(1, 1000)] = 1
    """Trials per grasp, each with its own seed (its own execution error)."""
    trial: TrialConfig = field(default_factory=TrialConfig)
    """The pre-grasp, approach, close, lift and hold, the success criterion and the execution error."""
    sim: SimConfig = field(default_factory=SimConfig)
    """The physics settings and where the robot stands."""
    ik: IkConfig = field(default_factory=IkConfig)
    """Inverse-kinematics tolerances and restarts."""
    log_every: PositiveInt = 8
    """Physics steps between the frames sent to Rerun (8 at 240 Hz: 30 frames a second)."""
    workers: NonNegativeInt = 0
    """Processes that run trials side by side (0: one per CPU core, at most 8). Every trial builds
    its own world, so the trials' outcomes do not depend on it."""



OUTPUTS = Outputs(
    trials=Artifact("trials.json", "one record per trial: method, grasp, object, outcome, lift height, contacts",
                    read=read_json),
    summary=Artifact("summary.json", "grasp success per method and per object", read=read_json),
    robot=Artifact("robot/yumi.urdf", "the robot the trials ran with"),
    metrics=Artifact("metrics.json", "trials and successes per method", read=read_json),
)


def check_inputs(p: Params, upstream) -> None:
    """A scene and at least one stage of grasps among the inputs."""
    from pipeline.engine.artifacts import declaring, listed

    if not declaring(upstream, "scene"):
        raise ParamError("inputs", f"expected the scene stage among the inputs (for the objects the robot meets); "
                                   f"got {listed(upstream)}")
    if not declaring(upstream, "grasps"):
        raise ParamError("inputs", f"expected at least one grasp stage among the inputs; got {listed(upstream)}")


def run(ctx, p: Params) -> None:
    from pipeline.robots.yumi.urdf import write_urdf
    from pipeline.sim.world import load_scene, robot_base_pose

    scene, methods, depths = _inputs(ctx, p)
    if p.top < 0 or p.repeats < 1:
        raise UserError(f"execute: top must be >= 0 and repeats >= 1 (got top = {p.top}, repeats = {p.repeats})")
    objects, table_friction = load_scene(scene, ctx.out / "collision")
    urdf = write_urdf(OUTPUTS.path(ctx.out, "robot"))
    jobs = []
    for method, grasps in methods:
        chosen = [g for g in grasps if g.get("collision_free", True) or not p.collision_free_only]
        for g in chosen[:p.top or None]:
            for r in range(p.repeats):
                jobs.append((method, g, r))
    viewer = TrialViewer(ctx, objects, robot_base_pose(p.sim)) if ctx.log.enabled else None
    specs = [_trial_spec(ctx, objects, method, g, r) for method, g, r in jobs]
    workers = min(p.workers or min(os.cpu_count() or 1, 8), len(jobs))
    setup = (objects, table_friction, urdf, p.sim, p.ik, p.trial, p.log_every, viewer is not None)
    records = []
    with _trials_run_by(workers, setup) as run_all:
        results = run_all(specs)
        for n, ((method, g, r), (result, frames)) in enumerate(ctx.track(zip(jobs, results), "grasp trials",
                                                                       total=len(jobs))):
            records.append(_record(ctx, viewer, n, method, g, r, specs[n], result, frames))
    OUTPUTS.path(ctx.out, "trials").write_text(json.dumps({"trials": records}, indent=1))
    summary = summarize(records, {m: len(g) for m, g in methods})
    for m, depth in depths.items():  # which depth each method's grasps were planned on, for the report
        if depth is not None:
            summary["methods"][m]["depth"] = depth
    OUTPUTS.path(ctx.out, "summary").write_text(json.dumps(summary, indent=1))
    ctx.write_metrics({"trials": len(records),
                       "success_rate": {m: s["success_rate"] for m, s in summary["methods"].items()},
                       "outcomes": {m: s["outcomes"] for m, s in summary["methods"].items()}})


def _inputs(ctx, p: Params):
    """The scene's ground-truth folder, [(method name, its grasps)] and {method name: the depth
    image its grasps were planned on} from the inputs: the one that declares the scene's objects
    and those that declare grasps."""
    if not ctx.input_names:
        raise UserError("execute: needs inputs: the scene stage and at least one grasp stage")
    scene, methods, depths = None, [], {}
    for inp in ctx.upstream():
        if inp.declares("scene"):
            scene = inp.path("ground_truth")
        elif inp.declares("grasps"):
            shown = f"{inp.relative('grasps')} (from stage {inp.name})"
            try:
                grasps = inp.read("grasps")["grasps"]
            except (KeyError, TypeError) as e:
                raise UserError(f"execute: {shown} is not a grasps file ({e.__class__.__name__}: {e})") from None
            for k, g in enumerate(grasps):
                if not all(len(np.ravel(g.get(key, []))) == 3 for key in ("centre", "closing_axis", "approach")):
                    raise UserError(f"execute: {shown}: grasp {k} needs `centre`, `closing_axis` and `approach`, "
                                    "three numbers each")
            methods.append((inp.name, grasps))
            depths[inp.name] = inp.read("metrics").get("depth") if inp.has("metrics") else None
        else:
            raise UserError(f"execute: input {inp.name} (kind {inp.kind}) declares neither a scene nor grasps")
    if scene is None:
        raise UserError("execute: no input declares the scene's objects; list the scene stage in `inputs`")
    if not methods:
        raise UserError("execute: no input declares grasps; list a grasp stage in `inputs`")
    return scene, methods, depths


def _trial_spec(ctx, objects, method: str, g: dict, repeat: int):
    """What one trial needs: the grasp, the object it is meant for and its seed."""
    from pipeline.sim.trial import Grasp, nearest_object

    opening = g.get("opening")
    grasp = Grasp(np.asarray(g["centre"], np.float64), np.asarray(g["closing_axis"], np.float64),
                  np.asarray(g["approach"], np.float64), None if opening is None else float(opening))
    contacts = np.asarray(g.get("contacts") or [g["centre"]], np.float64)
    target = nearest_object(objects, contacts)
    seed = zlib.crc32(f"{ctx.seed}/{method}/{g.get('rank', 0)}/{repeat}".encode())
    return grasp, target, seed


@contextmanager
def _trials_run_by(workers: int, setup: tuple):
    """A `map` of `_run_trial` over trial specs, in order: in this process, or in `workers`
    processes side by side (fresh interpreters, not forks: the stage's process may hold Taichi's
    threads)."""
    if workers <= 1:
        _start_worker(*setup)
        try:
            yield lambda specs: map(_run_trial, specs)
        finally:
            _stop_worker()
    else:
        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_start_worker,
                                   initargs=setup)
        try:
            yield lambda specs: pool.map(_run_trial, specs)
        except BrokenProcessPool:
            raise UserError("execute: a trial process died (pybullet itself crashed); run again with workers = 1 "
                            "to see where") from None
        finally:
            # On an error or Ctrl-C the trials not started are dropped, not waited for.
            pool.shutdown(wait=True, cancel_futures=True)


_WORKER: dict = {}
"""A trial process's scene, robot and settings (`_start_worker`)."""


def _start_worker(objects, table_friction, urdf, sim, ik_config, trial_config, log_every: int, record: bool) -> None:
    from pipeline.sim.ik import IkSolver
    from pipeline.sim.world import robot_base_pose

    base = robot_base_pose(sim)
    _WORKER.update(objects=objects, table_friction=table_friction, urdf=urdf, sim=sim, trial=trial_config,
                   log_every=log_every, record=record, ik=IkSolver(urdf, base, ik_config),
                   base_inv=np.linalg.inv(base))


def _stop_worker() -> None:
    if "ik" in _WORKER:
        _WORKER.pop("ik").close()


def _run_trial(spec):
    """One trial in this process's setting: its result and, where Rerun records, its frames."""
    from pipeline.sim.trial import run_trial

    grasp, target, seed = spec
    w = _WORKER
    frames = TrialFrames(w["objects"], w["base_inv"]) if w["record"] else None
    result = run_trial(w["objects"], w["table_friction"], w["urdf"], w["sim"], w["ik"], grasp, target, seed,
                       w["trial"], frames, w["log_every"])
    return result, frames


def _record(ctx, viewer, n: int, method: str, g: dict, repeat: int, spec, result, frames) -> dict:
    """Trial n's record for trials.json, its frames sent to Rerun."""
    if viewer:
        viewer.show(n, method, g, spec[0], result, frames)
    record = result.to_json()
    # Wall time goes to the manifest's timings, not the artifact: the same trial gives the same bytes.
    seconds = record.pop("wall_seconds")
    ctx.timings["trials"] = ctx.timings.get("trials", 0.0) + seconds
    ctx.timings["slowest trial"] = max(ctx.timings.get("slowest trial", 0.0), seconds)
    return {"trial": n, "method": method, "rank": g.get("rank"), "repeat": repeat, "quality": g.get("quality"),
            "grasp": {"centre": g["centre"], "closing_axis": g["closing_axis"], "approach": g["approach"]},
            **record}


def summarize(records: list[dict], planned: dict[str, int]) -> dict:
    """Success rate per method, and per method and object; counts of every outcome."""
    def block(rows: list[dict]) -> dict:
        counts = {o: sum(r["outcome"] == o for r in rows) for o in OUTCOMES}
        return {"trials": len(rows), "lifted": counts["lifted"],
                "success_rate": counts["lifted"] / len(rows) if rows else None, "outcomes": counts}

    methods = {}
    for m, count in planned.items():
        rows = [r for r in records if r["method"] == m]
        per_object = {}
        for name in sorted({r["target"] or "(no object)" for r in rows}):
            per_object[name] = block([r for r in rows if (r["target"] or "(no object)") == name])
        methods[m] = {"grasps_planned": count, **block(rows), "per_object": per_object}
    return {"methods": methods, "success": "the held object rose at least success_height and both fingers touch it"}
