"""One round of clutter removal (VGN's protocol): grasp the pile one object at a time until the
table is clear, two grasps in a row have failed, or no grasp is found.

A step: the depth camera's depth of the pile as it is now (for a NeRF method, after the rig has
captured the pile again and the NeRF has been updated on it; the first step takes the NeRF of the
untouched pile as given), grasps planned on it, and the best collision-free one executed by the
YuMi in a world of the pile as it is (pipeline/sim/trial.py). A lifted object is taken away; the
rest stay where physics left them (pipeline/declutter/pile.py).
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pipeline.declutter.capture import camera_depth, render_views
from pipeline.declutter.nerf_update import PileNerf
from pipeline.declutter.pile import Pile

NERF_METHODS = ("threshold", "vanilla")
CAMERA_METHODS = ("sensor", "truth")
METHODS = NERF_METHODS + CAMERA_METHODS

ENDS = {"clear": "the table is clear", "failures": "{} grasps failed in a row", "no_grasp": "no grasp was found"}


@dataclass
class RoundSettings:
    method: str
    threshold: float
    """m, per metre, of the threshold depth."""
    update_steps: int | None
    """NeRF steps of a warm-started update after a grasp; None: a new field from scratch each time."""
    max_failures: int
    min_quality: float
    """A grasp is executed only if its robust force closure exceeds this."""
    capture_seconds_per_view: float
    plan: object
    """pipeline/grasp/policy.PlanConfig."""
    trial: object
    sim: object
    seed: int
    device: str = "cpu"
    log_every: int = 8
    """Physics steps between a trial's recorded frames."""


@dataclass
class Step:
    """What one step saw, planned and did."""

    step: int
    objects: list[str]
    """On the table at the start of the step."""
    depth: np.ndarray
    planned: object | None
    """pipeline/grasp/planner.PlannedGrasps, or None when the depth held nothing to plan on."""
    grasp: dict | None
    """The executed grasp (grasps.json's form), None when no grasp was collision-free with
    enough quality."""
    result: object | None
    """pipeline/sim/trial.TrialResult."""
    removed: str | None = None
    lost: list[str] = field(default_factory=list)
    """Objects that ended off the workspace in this step."""
    nerf_steps: int = 0
    views: int = 0
    """Views captured for the NeRF in this step (0: none)."""
    seconds: dict[str, float] = field(default_factory=dict)
    """capture (the rig's time: views x capture_seconds_per_view, a depth camera's one shot),
    training, depth, planning, execution (the trial's simulated time: the robot's), and
    simulation (wall time of the ray tracer and physics that stand in for the world)."""
    frames: object | None = None

    def to_json(self) -> dict:
        r = self.result
        return {"step": self.step, "objects": self.objects, "views": self.views, "nerf_steps": self.nerf_steps,
                "candidates": 0 if self.planned is None else len(self.planned),
                "collision_free": 0 if self.planned is None else int((~self.planned.colliding).sum()),
                "grasp": None if self.grasp is None else {k: self.grasp[k] for k in (
                    "rank", "quality", "centre", "closing_axis", "approach", "opening", "contacts", "image")},
                "outcome": None if r is None else r.outcome, "target": None if r is None else r.target,
                "held": None if r is None else r.held, "detail": None if r is None else r.detail,
                "lift_height": None if r is None else r.lift_height, "removed": self.removed, "lost": self.lost}


def run_round(pile: Pile, nerf: PileNerf | None, camera, rig: list, first_views: int, s: RoundSettings, urdf, ik,
              on_step: Callable[[Step], None] | None = None, recorder_for=None) -> tuple[list[Step], str]:
    """Clear `pile`; every step is passed to `on_step` as it ends. `rig`: the capture cameras;
    `first_views`: how many views the first NeRF was trained on (the first step's capture).
    `recorder_for(objects)`, if given, makes a trial's recorder (pipeline/sim/replay.TrialFrames).
    Returns the steps and why the round ended (a key of ENDS)."""
    from pipeline.grasp.policy import plan
    from pipeline.sim.trial import Grasp, nearest_object, run_trial

    if s.method not in METHODS:
        raise ValueError(f"method {s.method!r}: expected one of {', '.join(METHODS)}")
    if s.method in NERF_METHODS and nerf is None:
        raise ValueError(f"method {s.method}: needs the pile's first NeRF")
    steps, failures, k = [], 0, 0
    while True:
        if not pile.poses:
            return steps, "clear"
        seconds: dict[str, float] = {}
        t = time.perf_counter()
        nerf_steps, views = 0, 0
        if s.method in NERF_METHODS:
            if k > 0:
                renderer = pile.scene.renderer(pile.placed(), s.device)
                captured = render_views(renderer, rig, pile.scene.render, seed=_seed(s.seed, "capture", k))
                views = len(rig)
                seconds["simulation"] = time.perf_counter() - t
                t = time.perf_counter()
                nerf_steps = nerf.update(captured, s.update_steps, seed=_seed(s.seed, "nerf", k))
                seconds["training"] = time.perf_counter() - t
            else:
                views = first_views
            seconds["capture"] = views * s.capture_seconds_per_view
            t = time.perf_counter()
            depth = nerf.depth(camera, s.method, s.threshold)
            seconds["depth"] = time.perf_counter() - t
        else:
            renderer = pile.scene.renderer(pile.placed(), s.device)
            depth = camera_depth(renderer, camera, s.method, pile.scene.sensor_model(), _seed(s.seed, "sensor", k))
            seconds["simulation"] = time.perf_counter() - t
            seconds["capture"] = s.capture_seconds_per_view
        t = time.perf_counter()
        rng = np.random.default_rng(_seed(s.seed, "plan", k))
        try:
            planned, _, _ = plan(depth, camera, s.plan, rng, device=s.device)
        except ValueError:  # nothing but speckles
            planned = None
        seconds["planning"] = time.perf_counter() - t
        chosen = None
        if planned is not None:
            # Ranked collision-free first, then by quality: the first is the best there is.
            usable = np.flatnonzero(~planned.colliding & (planned.robust_force_closure > s.min_quality))
            if usable.size:
                chosen = planned.to_json()[int(usable[0])]
        step = Step(k, pile.names, depth, planned, chosen, None, nerf_steps=nerf_steps, views=views, seconds=seconds)
        if chosen is None:
            steps.append(step)
            if on_step:
                on_step(step)
            return steps, "no_grasp"
        objects = pile.sim_objects()
        grasp = Grasp(np.asarray(chosen["centre"]), np.asarray(chosen["closing_axis"]),
                      np.asarray(chosen["approach"]), float(chosen["opening"]))
        target = nearest_object(objects, np.asarray(chosen["contacts"]))
        lost_before = len(pile.lost)
        taken = []
        recorder = recorder_for(objects) if recorder_for else None
        t = time.perf_counter()
        result = run_trial(objects, pile.scene.table_friction, urdf, s.sim, ik, grasp, target,
                           _seed(s.seed, "trial", k), s.trial, recorder, s.log_every,
                           after=lambda world, res: taken.append(pile.after_trial(objects, world, res)))
        seconds["simulation"] = seconds.get("simulation", 0.0) + time.perf_counter() - t
        seconds["execution"] = result.sim_seconds
        step.result, step.frames = result, recorder
        step.removed = taken[0] if taken else None
        step.lost = pile.lost[lost_before:]
        steps.append(step)
        if on_step:
            on_step(step)
        failures = 0 if result.outcome == "lifted" else failures + 1
        if failures >= s.max_failures:
            return steps, "failures"
        k += 1


def summary(steps: list[Step], objects: int, end: str, max_failures: int = 2) -> dict:
    """The round's counts as VGN reports them: grasps tried and lifted (GSR = lifted / tried) and
    objects cleared by grasps (DR = cleared / objects in the pile)."""
    tried = [st for st in steps if st.result is not None]
    lifted = sum(st.result.outcome == "lifted" for st in tried)
    cleared = sum(st.removed is not None for st in steps)
    return {"objects": objects, "grasps": len(tried), "lifted": lifted, "cleared": cleared,
            "lost": sum(len(st.lost) for st in steps), "steps": len(steps), "end": end, "end_reason": ENDS[end].format(max_failures),
            "grasp_success_rate": lifted / len(tried) if tried else None, "declutter_rate": cleared / objects}


def _seed(seed: int, what: str, step: int) -> int:
    return zlib.crc32(f"{seed}/{what}/{step}".encode())
