"""One round of clutter removal: the YuMi clears a pile of glass one grasp at a time, each grasp
planned on the pile as one depth method sees it now (pipeline/declutter/round.py for the step,
the protocol and its ends).

Inputs: a scene stage (the pile: its objects, board, lights, cameras and render settings, and
the depth camera, its sensor) and, for the NeRF methods (threshold, vanilla), a train stage whose
model of the untouched pile the first step renders; after each grasp the rig captures the pile
again and the NeRF is updated, warm-started from the previous field (Evo-NeRF) or trained from
scratch. The sensor and truth methods take the depth camera's own view of the pile at each step.
Writes round.json (every step: the objects on the table, the grasp executed, its outcome, what
was taken away; the round's counts), times.json (each step's seconds by phase), steps/NN.png
(each step's depth with the executed grasp drawn), steps/NN.npy (the depth it planned on)
and metrics.json. In Rerun: each step's depth and grasp on the `step` timeline, and the robot's
trial on `sim_time`.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np

from pipeline.engine.artifacts import Artifact, Outputs, read_json
from pipeline.engine.errors import UserError
from pipeline.engine.params import ParamError, PositiveFloat, PositiveInt, Range
from pipeline.grasp.policy import PlanConfig
from pipeline.sim.ik import IkConfig
from pipeline.sim.trial import TrialConfig
from pipeline.sim.world import SimConfig


@dataclass
class Params:
    method: Literal["threshold", "vanilla", "sensor", "truth"] = "threshold"
    """The depth the grasps are planned on: Dex-NeRF's threshold depth or the NeRF's expected
    depth (vanilla), both of the NeRF kept up to date; the structured-light sensor's; or the true
    first surface (what a perfect transparency-aware depth camera would give: the upper bound)."""
    threshold: PositiveFloat = 15.0
    """m of the threshold depth, density per metre (the paper's 15)."""
    warm_start: bool = True
    """After a grasp, update the NeRF from the previous one's weights for `update_steps` steps
    (Evo-NeRF); false: train a new one from scratch, as many steps as the input's, every time."""
    update_steps: Annotated[int, Range(1, 10_000_000)] = 500
    """NeRF steps of a warm-started update."""
    views: Annotated[int, Range(0, 100_000)] = 0
    """Views the rig captures for an update: this many of the scene's training cameras, evenly
    spread over them (0: all of them). The first step's NeRF is the input's, of all its views."""
    capture_seconds_per_view: PositiveFloat = 0.25
    """The real rig's time per captured view, seconds (a camera carried from view to view by an
    arm at about 4 views a second); a step's capture time is its views times this, and one view's
    time for the depth camera's single shot (sensor, truth)."""
    max_failures: Annotated[int, Range(1, 100)] = 2
    """The round ends after this many failed grasps in a row (VGN: 2)."""
    min_quality: Annotated[float, Range(0, 1, hi_open=True)] = 0.0
    """A grasp is executed only if its robust force closure (Dex-Net's quality, 0 to 1) exceeds
    this; when none does, no grasp is found and the round ends. At 0, any grasp with some force
    closure: one with none is sure to fail in the planner's own model of the contacts."""
    plan: PlanConfig = field(default_factory=PlanConfig)
    """Grasp planning on each step's depth, as the grasp stage plans."""
    trial: TrialConfig = field(default_factory=TrialConfig)
    """Each grasp's approach, close, lift and hold, and its success criterion."""
    sim: SimConfig = field(default_factory=SimConfig)
    """The physics settings and where the robot stands."""
    ik: IkConfig = field(default_factory=IkConfig)
    """Inverse-kinematics tolerances and restarts."""
    log_every: PositiveInt = 8
    """Physics steps between the frames of a trial sent to Rerun."""


OUTPUTS = Outputs(
    round=Artifact("round.json", "every step (objects on the table, grasp, outcome, what was taken away) and the "
                   "round's counts (grasps, lifted, cleared, why it ended)", read=read_json),
    times=Artifact("times.json", "each step's seconds: capture (the rig's), training, depth, planning, execution "
                   "(simulated: the robot's) and simulation (wall time of the world's stand-ins)", read=read_json),
    steps=Artifact("steps", "each step's depth in false colour with the executed grasp drawn, NN.png, and the "
                   "depth camera's z-depth it planned on, NN.npy (metres, NaN holes)"),
    robot=Artifact("robot/yumi.urdf", "the robot the trials ran with"),
    metrics=Artifact("metrics.json", "the round's counts and its time by phase", read=read_json),
)


def check_inputs(p: Params, upstream) -> None:
    """A scene among the inputs; for a NeRF method a train stage too, its occupancy threshold
    under m."""
    from pipeline.engine.artifacts import declaring, listed

    if not declaring(upstream, "scene"):
        raise ParamError("inputs", f"expected the pile's scene stage among the inputs; got {listed(upstream)}")
    if p.method in ("threshold", "vanilla"):
        if not declaring(upstream, "model"):
            raise ParamError("inputs", f"method {p.method} plans on a NeRF: expected a train stage among the inputs; "
                                       f"got {listed(upstream)}")
        for stage in upstream:
            if stage.kind == "train" and stage.params.occupancy_threshold >= p.threshold:
                raise ParamError("threshold", f"expected m above the occupancy_threshold = "
                                              f"{stage.params.occupancy_threshold:g} of train stage {stage.name}, "
                                              f"got {p.threshold:g}")


def run(ctx, p: Params) -> None:
    from pipeline.cameras import Camera
    from pipeline.declutter.nerf_update import PileNerf
    from pipeline.declutter.pile import Pile
    from pipeline.declutter.round import NERF_METHODS, RoundSettings, run_round, summary
    from pipeline.formats.transforms import read_transforms
    from pipeline.robots.yumi.urdf import write_urdf
    from pipeline.scenes.recorded import RecordedScene
    from pipeline.sim.ik import IkSolver
    from pipeline.sim.replay import TrialFrames, TrialViewer
    from pipeline.sim.world import robot_base_pose

    scene_in = ctx.provider("scene", "list the pile's scene stage in `inputs`")
    if not scene_in.has("sensor_camera"):
        raise UserError(f"declutter: scene {scene_in.name} has no depth camera (its sensor is off: set "
                        "sensor.enabled = true)")
    recorded = RecordedScene.load(scene_in.path("ground_truth"))
    camera = Camera.from_json(scene_in.read("sensor_camera"))
    rig, _, _ = read_transforms(scene_in.path("train_views"))
    first_views = len(rig)
    if p.views:
        rig = [rig[i] for i in np.unique(np.linspace(0, len(rig) - 1, min(p.views, len(rig))).round().astype(int))]
    nerf = None
    if p.method in NERF_METHODS:
        from pipeline.nerf.taichi_device import init_taichi

        trained = ctx.provider("model", "list the train stage of the pile in `inputs`")
        try:
            with np.load(trained.path("model")) as state:
                nerf = PileNerf(dict(state))
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as e:
            raise UserError(f"declutter: {trained.relative('model')} of stage {trained.name} is not a NeRF model "
                            f"({type(e).__name__}: {e})") from None
        init_taichi(ctx.device, ctx.seed, "declutter")
    device = "cpu" if ctx.device in ("cpu", "auto") else ctx.device
    urdf = write_urdf(OUTPUTS.path(ctx.out, "robot"))
    base = robot_base_pose(p.sim)
    ik = IkSolver(urdf, base, p.ik)
    pile = Pile.of(recorded, workspace=float(recorded.render["board"]["half"]))
    n_objects = len(recorded.objects)
    settings = RoundSettings(p.method, p.threshold, p.update_steps if p.warm_start else None, p.max_failures,
                             p.min_quality, p.capture_seconds_per_view, p.plan, p.trial, p.sim, ctx.seed, device,
                             p.log_every)
    (ctx.out / "steps").mkdir()
    viewer = TrialViewer(ctx, pile.sim_objects(), base) if ctx.log.enabled else None
    base_inv = np.linalg.inv(base)
    cleared = []
    with ctx.progress(n_objects, f"clearing {n_objects} objects ({p.method})") as bar:
        def on_step(step) -> None:
            _picture(ctx, step, camera, p)
            if step.removed:
                cleared.append(step.removed)
            bar.update(completed=len(cleared), description=f"step {step.step}: "
                       f"{step.result.outcome if step.result else 'no grasp'}; {len(cleared)}/{n_objects} cleared")
            if viewer is not None:
                _log_step(ctx, viewer, step, camera, recorded)

        try:
            steps, end = run_round(pile, nerf, camera, rig, first_views, settings, urdf, ik, on_step,
                                   (lambda objects: TrialFrames(objects, base_inv)) if viewer is not None else None)
        finally:
            ik.close()
    counts = summary(steps, n_objects, end, p.max_failures)
    OUTPUTS.path(ctx.out, "round").write_text(json.dumps({
        "method": p.method, "warm_start": p.warm_start, "pile": scene_in.name, "layout": recorded.layout,
        "object_names": [o.name for o in recorded.objects],
        "schedule": {"first_nerf_steps": None if nerf is None else nerf.train_cfg.iterations,
                     "update_steps": (p.update_steps if p.warm_start else "from scratch")
                     if nerf is not None else None, "views_per_update": len(rig) if nerf is not None else 0},
        **counts, "steps": [st.to_json() for st in steps]}, indent=1))
    OUTPUTS.path(ctx.out, "times").write_text(json.dumps({"steps": [st.seconds for st in steps]}, indent=1))
    total = {}
    for st in steps:
        for k, v in st.seconds.items():
            total[k] = total.get(k, 0.0) + v
    ctx.timings.update({f"round: {k}": v for k, v in total.items()})
    ctx.write_metrics({**counts, "method": p.method, "warm_start": p.warm_start})


def _picture(ctx, step, camera, p: Params) -> None:
    """steps/NN.png: the step's depth in false colour, the executed grasp's jaws drawn white."""
    import cv2

    from pipeline.grasp.jaw_lines import draw_jaws
    from pipeline.scenes.contact_sheet import colorize_depth

    rgb = np.ascontiguousarray(colorize_depth(step.depth))
    g = step.grasp
    if g is not None:
        im = g["image"]
        draw_jaws(rgb, im["u"], im["v"], im["angle"], p.plan.sampler.gripper_width / 2 * camera.fx / im["depth"],
                  (255, 255, 255), 2)
    cv2.imwrite(str(ctx.out / "steps" / f"{step.step:02d}.png"), rgb[..., ::-1])
    np.save(ctx.out / "steps" / f"{step.step:02d}.npy", step.depth.astype(np.float32))


def _log_step(ctx, viewer, step, camera, recorded) -> None:
    """The step in Rerun: its depth, the grasp and the trial, and the objects taken away."""
    log = ctx.log
    log.set_time("step", step.step)
    log.camera("world/depth_camera", camera, depth=step.depth)
    if step.result is not None:
        viewer.show(step.step, ctx.name, step.grasp, _grasp(step.grasp), step.result, step.frames)
    gone = [o.name for o in recorded.objects if o.name not in step.objects] + ([step.removed] if step.removed else []) \
        + step.lost
    for name in gone:
        log.clear(f"world/objects/{name}")


def _grasp(g: dict):
    from pipeline.sim.trial import Grasp

    return Grasp(np.asarray(g["centre"]), np.asarray(g["closing_axis"]), np.asarray(g["approach"]),
                 float(g["opening"]))
