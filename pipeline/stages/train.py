"""An Instant-NGP-style NeRF trained with handwritten Taichi kernels (no autograd framework).

Reads the training and held-out views (transforms files and images) of the first input that
declares them (a scene or calibrate stage), scored against the true cameras and depths of a
scene input where one is listed;
writes model.npz (every parameter, the occupancy grid, the scene box, the configuration),
metrics.json (loss curve, train and test PSNR, samples; no wall-clock values: the seconds go to
the manifest's timings), checkpoints/model_NNNNN.npz at the iterations asked for,
and test-view renders under test/ (none when the dataset has no test views).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np

from pipeline.engine.artifacts import Artifact, Outputs, read_json
from pipeline.engine.errors import UserError
from pipeline.formats.transforms import usable_box
from pipeline.engine.params import Fraction, NonNegativeFloat, NonNegativeInt, ParamError, PositiveFloat, Range

Steps = Annotated[int, Range(1, 10_000_000)]
"""A count of training steps."""


@dataclass
class Params:
    iterations: Steps = 5000
    """Training steps (about 3.7 minutes for the default scene on 2 CPU cores)."""
    target_samples: Annotated[int, Range(1, 1 << 22)] | None = None
    """Samples per step; the rays per step adapt to it. Unset: 16384 on the CPU (on 2 cores many
    small steps learn faster than few large ones: benchmarks/history/training.md, "Train: NeRF on
    the CPU"), 2^18 on CUDA."""
    lr: PositiveFloat = 0.01
    """Adam learning rate (decayed by 3x at 60 % and 10x at 85 % of training)."""
    step_size: Annotated[float, Range(1e-5, 0.1)] = 0.0015
    """Ray-marching step in world units (metres): fine enough for millimetre depth."""
    levels: Annotated[int, Range(1, 32)] | None = None
    """Hash-grid levels. Unset: 8 (on CUDA too; Instant-NGP's 16 levels of 2^19 entries
    overfit a capture of the default scene's size, see DEVICE_DEFAULTS)."""
    log2_table: Annotated[int, Range(1, 24)] | None = None
    """log2 of the hash-table entries per level. Unset: 16."""
    base_resolution: Annotated[int, Range(1, 1 << 16)] = 16
    """Coarsest grid resolution over the scene box's longest side."""
    max_resolution: Annotated[int, Range(1, 1 << 16)] | None = None
    """Finest grid resolution over the scene box's longest side (the shorter sides get
    proportionally fewer cells, so that cells are cubes). Unset: 1024 (0.8 mm cells over the
    default 0.8 m table)."""
    hidden: Annotated[int, Range(1, 256)] | None = None
    """Hidden-layer width of both networks. Unset: 32."""
    occupancy_cell: PositiveFloat = 0.006
    """Edge of an occupancy-grid cell in metres (each axis of the scene box gets as many cells
    as fit, at most 512)."""
    occupancy_threshold: NonNegativeFloat = 5.0
    """Density per metre above which a cell is marched through; must stay below the threshold m
    of every depth stage this one feeds (checked when the stages file loads), or glass is
    skipped as empty."""
    occupancy_warmup: Annotated[int, Range(0, 10_000_000)] = 64
    """Steps before empty space is skipped."""
    occupancy_rewarm: Fraction = 0.2
    """Every this fraction of the training, every cell of the occupancy grid is marched again for
    `occupancy_warmup` steps, as at the start (0: a culled cell stays culled). A culled cell gets
    no gradient, and the distortion loss thins a clear wall below the occupancy threshold on its
    way: a singulated beaker's and tumbler's walls read see-through on 38-39 % of their glass and
    no grasp held. Rewarmed every fifth of the training, under 1 %, and the beaker lifts 10/10;
    once, half-way, the beaker's wall stayed out (benchmarks/history/training.md,
    "Walls culled for good")."""
    checkpoints: list[Steps] = field(default_factory=list)
    """Iterations at which to save checkpoints/model_NNNNN.npz as well."""
    preview_every: NonNegativeInt = 100
    """Log a preview of a held-out view to Rerun every this many steps (0: never)."""
    occupancy_log_every: NonNegativeInt = 500
    """Log the occupied cells of the occupancy grid to Rerun as points every this many steps
    (0: never)."""
    test_views: NonNegativeInt = 0
    """Held-out views to evaluate at the end (0: all)."""
    distortion: NonNegativeFloat = 0.05
    """Weight of Mip-NeRF 360's distortion loss, which gathers each ray's weight in one place: the
    haze a straight-ray field paints round clear objects (refraction seen as density), which
    grasps close on, goes to the surface behind it (0: off, the paper's plain photometric loss)."""
    distortion_cap: Annotated[float, Range(0, 10)] = 0.03
    """Metres: the longest distance the distortion loss charges a pair of a ray's samples for (0:
    no cap; nothing when `distortion` is 0). Uncapped, a glass pays for the whole distance to the
    table it shows, so a weight that clears a small object's halo pushes a tall vessel's walls out
    of the field (58 % of the default clutter's glass see-through at 0.05); capped at 3 cm it pays
    no more than a small object's haze does (benchmarks/history/training.md, "Cubic cells
    and the capped distortion loss")."""
    distortion_ramp: Fraction = 0.5
    """Fraction of the training over which the distortion weight rises linearly from 0 to
    `distortion` (0: the full weight from the first step). Ramped in over the first half, ten runs
    (five seeds on two layouts) each lifted 9-10/10, where with the full weight from the start one
    of them lifted 8/10, and the tape dispenser's top and the safety glasses' lenses read
    see-through less often (benchmarks/history/training.md, "The train stage's defaults over
    seeds")."""
    opaque_floor: bool = True
    """Nothing is seen through the scene box's floor: rays that leave the box through it see
    black, not the learned environment map. Right for a tabletop capture whose box floor lies in
    or just under the table. Without it the environment's lower half, seen through a half-clear
    table, let a field leave the table's plain margin out and float a haze 4-11 cm above it
    instead: one training seed in four scored 23 dB held out against 26.9 so, and vanilla depth
    lost the table's dark squares (benchmarks/history/training.md, "Training over seeds"). Turn it
    off for a capture of objects in the air."""
    near_plane: Annotated[float, Range(0, 0.9)] = 0.5
    """Every camera's rays start this fraction of the cameras' median distance to the scene box's
    centre in front of it (0: at the camera), held-out views alike. Nothing a single view
    crosses just in front of itself is trained, so no view can paint floaters there for itself.
    On `experiments/seeds.toml`'s layout 1, whose box top passes a few cm from the 40-degree
    ring, the grasps had closed on such floaters (2/10, 7/10 and 0/10 lifted under three seeds);
    at 0.5 five seeds lift 6-10/10 there and 9-10/10 on the default scene (benchmarks/history/
    training.md, "The near plane over five seeds"). Keep it short of the nearest object: a capture whose
    cameras come closer to the objects than half their median distance to the box wants less."""
    view_ramp: Fraction = 0.0
    """Fraction of the training over which the colour network's view dependence fades in (0:
    from the start)."""
    refine_poses: bool = False
    """Refine the training views' poses with the field (a rigid correction per view, learned from
    the photometric loss's gradient at each ray's samples; kernels/nerf/pose_gradient.py), and
    write them as transforms.json. The default scene's poses, each perturbed by up to 1 degree
    and 1 cm, came back from medians of 0.52 degrees and 5.4 mm to 0.11 degrees and 1.5 mm in 5000
    steps, and the held-out PSNR after test-time alignment (align_test_steps) to 0.35 dB under
    training on the true poses (benchmarks/RESULTS.md, "Camera refinement in training"); in
    10 000 steps (CUDA) to 0.04-0.06 degrees and 0.2-0.3 mm after the best similarity, within
    0.4 dB ("Camera refinement on CUDA"). Not with view_ramp."""
    pose_lr: PositiveFloat = 1e-4
    """Adam's learning rate for the pose corrections (radians and world units a step), decayed as
    `lr`. At 1e-3 a correction that turned each camera about the world's origin wandered off
    (2.6 degrees and 49 mm after 500 steps on the default scene)."""
    pose_delay: Fraction = 0.1
    """With refine_poses: fraction of the training for which the pose corrections are held while
    the field takes form; their learning rate then rises over as many steps again. From the first
    step, the default scene's true poses wandered to 0.12 degrees and 2.4 mm (medians) within 500
    steps, and were built into the field; held for the first tenth, they stayed within 0.04
    degrees and 0.8 mm, and poses perturbed by up to 1 degree and 1 cm came back to 0.11 degrees
    and 1.5 mm instead of 0.13 degrees and 3.6 mm (benchmarks/history/calibration_and_poses.md, "Camera
    refinement in training")."""
    pose_pivot: Annotated[float, Range(0, 2)] = 0.0
    """Where a view's correction turns its camera: about the point on its optical axis this
    fraction of its distance to the scene box's centre in front of it (0: about its own centre;
    1: at the scene's depth, where a turn orbits the scene and a move shifts the image)."""
    hold_pose_frame: bool = True
    """With refine_poses: keep the refined cameras in the frame of the given ones (the similarity
    between them, scale, turn and shift of all cameras together, is taken out of the corrections
    every few steps; the turn is their orientations', which a board fixes better than the turn of
    their centres; fitted robustly, so that the few cameras a calibration placed worst do not set
    it). A NeRF cannot see that frame, only the calibration's board can: left free,
    the refined cameras of the default scene and of a second layout drifted 0.1-0.15 % in scale
    (0.9 mm at the cameras' 0.6 m) while their errors against each other fell to 0.4 mm."""
    refine_focal: bool = False
    """With refine_poses: refine one scale of the focal lengths all views share as well, for a
    camera whose focal length is only guessed (transforms.json then holds the refined ones). With
    hold_pose_frame = false each camera moves back along its axis with it, so that the scene keeps
    its size in the image: 5000 steps bring a guess 10 % short to within 0.04 % and one 10 % long
    to within 0.5-1.1 %. A held frame would take that move back out: there the focal length
    changes alone and recovers slowly (benchmarks/history/calibration_and_poses.md, "The
    focal length refined as a dolly zoom")."""
    align_test_steps: NonNegativeInt = 300
    """With refine_poses: the field trains in the frame of its refined cameras, so each held-out
    view's pose is first fitted to its image with the field frozen (BARF's test-time alignment:
    this many steps) and then scored. The PSNR on the given held-out poses is reported beside it
    (0: no alignment)."""
    place_unplaced: bool = True
    """With refine_poses: place the training views the calibration left out with first guesses
    of their poses (calibrate's transforms_unplaced.json) by fitting each guess to its image with
    the trained field frozen (PLACE_STEPS steps); a view whose best fit scores within
    PLACE_MARGIN_DB of the held-out views (of the training views where none are held out) joins
    transforms.json, marked `"placed": "by the field"`, and the others are listed with their
    reasons. It does not train on them. A field frozen after 5000 steps placed views up to 2
    degrees and 2.5 cm off to within 0.05 degrees and 0.3 mm (benchmarks/history/
    calibration_and_poses.md, "How far off a view may start")."""
    early_stop_every: NonNegativeInt = 0
    """Every this many steps, render the threshold depth (m = 15 per metre) of a view straight
    down on the scene box and stop once it has settled: at two checks in a row, at most
    `early_stop_change` of its pixels moved by more than 5 mm (0: train all `iterations`). The
    learning-rate schedule stays that of `iterations`. Replayed on a default-scene training's
    checkpoints every 250 steps, it stops at 3750 of 5000, where the grasps lift 10/10
    (benchmarks/RESULTS.md, "Early stop against lifts")."""
    early_stop_change: Fraction = 0.05
    """Share of the overhead view's pixels that may still change when training stops early."""
    seed: Annotated[int, Range(0, 2**63 - 1)] | None = None
    """Training seed: the field's initialisation and the rays drawn each step. Unset: the
    pipeline seed. A matrix over it trains one dataset under several seeds."""

    def check_params(self) -> None:
        if self.refine_focal and not self.refine_poses:
            raise ParamError("refine_focal", "expected refine_poses = true with it (the focal correction learns "
                                             "with the poses)")
        if self.refine_poses and self.view_ramp > 0:
            raise ParamError("refine_poses", "not with view_ramp: the pose corrections' gradient takes the view "
                                             "directions unscaled (set view_ramp = 0)")
        finest = self.max_resolution if self.max_resolution is not None else min(
            d["max_resolution"] for d in DEVICE_DEFAULTS.values())
        if self.base_resolution > finest:
            raise ParamError("base_resolution", f"expected at most the finest resolution (max_resolution = {finest}), "
                                              f"got {self.base_resolution}")


DEVICE_DEFAULTS = {
    # Measured on 2 CPU cores (benchmarks/history/training.md). CUDA takes the same field with 16
    # times the samples a step: Instant-NGP's sizes (16 levels of 2^19 entries, up to 2048 cells,
    # hidden 64: 16.8 M parameters against the default capture's 3.2 M pixels) overfit it, held-out
    # PSNR falling from 24.1 dB after 3 s to 22.7 dB after 20 s on an H200 while the training
    # views reached 29.3 dB; this field at 2^18 samples a step (the same steps, run on the CPU) held
    # 26.1 dB held-out and on the training views after 1527 steps, and its threshold depth gave
    # 10/10 lifts after 477 (benchmarks/history/gpu_speed.md, "Which field the train stage takes
    # on CUDA"). A capture of many more pixels can ask for the larger sizes through the parameters
    # above.
    "cpu": {"target_samples": 16384, "levels": 8, "log2_table": 16, "max_resolution": 1024, "hidden": 32},
    "cuda": {"target_samples": 1 << 18, "levels": 8, "log2_table": 16, "max_resolution": 1024, "hidden": 32},
}


PLACE_STEPS = 1000
"""Adam steps that fit a left-out view's guess to the frozen field (`place_unplaced`)."""
PLACE_LR = 1e-3
"""Their learning rate, decayed tenfold: a view 2 degrees and 2.5 cm off came to 0.05 degrees and
0.3 mm; the held-out views' 300 steps at 3e-4 are made for poses a tenth of a degree off."""
PLACE_MARGIN_DB = 3.0
"""A placed view's PSNR may fall this far under the reference views' median: one fitted to
within 0.1 degrees scores as a held-out view does, one that did not come in 5 dB or more under."""


OUTPUTS = Outputs(
    model=Artifact("model.npz", "the NeRF: every parameter, the occupancy grid, the scene box, the configuration"),
    checkpoint=Artifact("checkpoints/model_{iteration:05d}.npz", "the NeRF at a training iteration `checkpoints` "
                        "lists (none past an early stop)", optional=True),
    views=Artifact("transforms.json", "the training views with their refined poses", when=lambda p: p.refine_poses),
    test_renders=Artifact("test", "the held-out views rendered, NNN.png", optional=True),
    metrics=Artifact("metrics.json", "loss curve, PSNR, samples, the poses' errors", read=read_json),
)


def check_inputs(p: Params, upstream) -> None:
    """An input that declares training views."""
    from pipeline.engine.artifacts import declaring, listed

    if not declaring(upstream, "train_views"):
        raise ParamError("inputs", f"expected a stage that declares training views (a scene or calibrate stage) "
                                   f"among the inputs; got {listed(upstream)}")


def resources(p: Params, device: str) -> dict[str, float]:
    """What a task of this stage asks a Ray cluster for (`--executor ray`): a GPU when the
    pipeline's device is cuda (training on it), else one CPU."""
    return {"num_cpus": 1, "num_gpus": 1} if device == "cuda" else {"num_cpus": 1}


def run(ctx, p: Params) -> None:
    from pipeline.cameras import Camera
    from pipeline.nerf.field import FieldConfig, box_aspect
    from pipeline.nerf.taichi_device import init_taichi
    from pipeline.nerf.trainer import TrainConfig, Trainer

    data = _Dataset.of(ctx)
    stage = data.name
    # Messages name the input stage's file, not its folder in the store (objects/<id>/).
    shown = data.shown("train_views")
    if not (p.distortion >= 0 and math.isfinite(p.distortion)):
        raise UserError(f"train: distortion = {p.distortion}; expected a weight of 0 or more")
    train, doc, _ = _load_views(data.path("train_views"), shown, need_box=True)
    box = usable_box(doc)
    # World units: metres unless the dataset says otherwise; the depth stage states its density
    # threshold per metre and converts with this.
    metres_per_unit = doc.get("metres_per_unit", 1.0)
    if not isinstance(metres_per_unit, (int, float)) or not metres_per_unit > 0:
        raise UserError(f"train: {shown}: metres_per_unit = {metres_per_unit!r}; expected a positive number")
    # No test split (a scene's cameras.test_every = 0, a dataset of training views only): train,
    # and report no held-out scores.
    test, _, test_cams = (_load_views(data.path("test_views"), data.shown("test_views"), box=box, allow_empty=True)
                          if data.has("test_views") else (None, None, []))
    seed = ctx.seed if p.seed is None else p.seed
    arch = init_taichi(ctx.device, seed, "train")

    sizes = {k: v if getattr(p, k) is None else getattr(p, k)
             for k, v in (DEVICE_DEFAULTS["cuda" if arch == "cuda" else "cpu"]).items()}
    # Cubic hash-grid cells: a tabletop box is a fraction as tall as it is wide, and cells as flat
    # as the box put many times the cells (and hash collisions) into each level that its contents
    # need (benchmarks/history/training.md, "Cubic cells and the capped distortion loss").
    fcfg = FieldConfig(sizes["levels"], 2, sizes["log2_table"], p.base_resolution, sizes["max_resolution"],
                       sizes["hidden"], aspect=box_aspect(box))
    tcfg = TrainConfig(iterations=p.iterations, target_samples=sizes["target_samples"],
                       max_rays=max(8192, sizes["target_samples"] // 4), lr=p.lr, step_size=p.step_size,
                       occupancy_cell=p.occupancy_cell, occupancy_threshold=p.occupancy_threshold,
                       occupancy_warmup=p.occupancy_warmup, occupancy_rewarm=p.occupancy_rewarm,
                       distortion=p.distortion,
                       distortion_cap=p.distortion_cap / metres_per_unit, distortion_ramp=p.distortion_ramp,
                       view_ramp=p.view_ramp,
                       near_plane=p.near_plane, opaque_floor=p.opaque_floor,
                       refine_poses=p.refine_poses, pose_lr=p.pose_lr, pose_pivot=p.pose_pivot,
                       pose_delay=p.pose_delay, hold_pose_frame=p.hold_pose_frame,
                       refine_focal=p.refine_focal,
                       seed=seed)
    started = time.perf_counter()
    try:
        trainer = Trainer(fcfg, tcfg, train, box)
    except OverflowError as e:  # a capture too large to index
        raise UserError(f"train: {shown}: {e}") from None
    setup = time.perf_counter() - started
    (ctx.out / "checkpoints").mkdir()
    curve, samples_total = [], 0
    convergence = None
    if p.early_stop_every:
        from pipeline.nerf.convergence import DepthConvergence

        convergence = DepthConvergence(box)
    checks, settled, stopped = [], 0, None
    t0 = time.perf_counter()
    with ctx.progress(p.iterations, "training") as bar:
        for it in range(1, p.iterations + 1):
            try:
                loss, n = trainer.step(want_loss=it % 10 == 0 or it == 1)
            except FloatingPointError as e:
                raise UserError(f"train: diverged: {e}") from None
            samples_total += n
            if it % 10 == 0 or it == 1:
                curve.append([it, loss])
                ctx.log.set_time("iteration", it)
                ctx.log.scalar("loss", loss)
                ctx.log.scalar("psnr_train", -10 * math.log10(max(loss, 1e-12)))
                if tcfg.distortion > 0:
                    ctx.log.scalar("distortion", trainer.last_distortion)
            if it % 100 == 0:
                _check_finite(trainer, it)
            if it in p.checkpoints:
                np.savez(OUTPUTS.path(ctx.out, "checkpoint", iteration=it),
                         **_model(trainer, fcfg, tcfg, it, metres_per_unit))
            if p.preview_every and it % p.preview_every == 0 and test is not None and ctx.log.enabled:
                _preview(ctx, trainer, test, test_cams, it)
            if p.occupancy_log_every and (it % p.occupancy_log_every == 0 or it == p.iterations) and ctx.log.enabled:
                ctx.log.points("occupancy", trainer.occupied_cells(), colors=[90, 160, 255],
                               radii=0.4 * tcfg.occupancy_cell)
            bar.advance()
            # Not while the occupancy grid is rewarmed: its bitfield holds every cell then.
            if convergence is not None and it % p.early_stop_every == 0 and it < p.iterations and \
                    not trainer.rewarming:
                change = convergence.check(_model(trainer, fcfg, tcfg, it, metres_per_unit))
                if change is not None:
                    checks.append([it, change])
                    ctx.log.scalar("depth_change", change)
                    settled = settled + 1 if change <= p.early_stop_change else 0
                    if settled >= 2:
                        stopped = it
                        break
    train_seconds = time.perf_counter() - t0
    steps_run = stopped or p.iterations
    np.savez(OUTPUTS.path(ctx.out, "model"), **_model(trainer, fcfg, tcfg, steps_run, metres_per_unit))
    # The model's cost goes to the manifest (`pipeline show`, the report's training time), not
    # to metrics.json: CPU training is deterministic, and a retrained model of the same bytes
    # must leave what reads it fresh (early cutoff), which a wall-clock field would defeat.
    ctx.timings.update({"setup and compile": setup, "training": train_seconds})

    metrics = {"iterations": steps_run, "loss_curve": curve, "final_loss": curve[-1][1],
               "psnr_train": -10 * math.log10(max(curve[-1][1], 1e-12)), "device": arch,
               "parameters": trainer.field.n_params, "samples_per_step_target": sizes["target_samples"],
               "samples_total": samples_total, "test_views": 0}
    if p.refine_poses:
        metrics["pose_refinement"] = _refined_poses(trainer, train, data, metres_per_unit)
    if convergence is not None:
        metrics["early_stop"] = {"stopped_at": stopped, "iterations_asked": p.iterations, "checks": checks}
    if test is not None and test_cams:
        chosen = len(test_cams) if not p.test_views else min(p.test_views, len(test_cams))
        test_cams = test_cams[:chosen]
        if p.refine_poses and p.align_test_steps:
            # Scored on the given poses too, quickly (no images written), then on the aligned ones.
            given = _evaluate(ctx, trainer, test, test_cams, data, write=False)
            with ctx.progress(1, "aligning the held-out views") as bar:
                c2w, intr = trainer.align_views(_subset(test, chosen), p.align_test_steps)
                bar.advance()
            aligned = [Camera(c.width, c.height, *map(float, k), pose) for c, k, pose in zip(test_cams, intr, c2w)]
            metrics["pose_refinement"]["test_alignment"] = _test_alignment(test_cams, aligned, data,
                                                                           metres_per_unit)
            metrics["psnr_test_given_poses"] = given["psnr_test"]
            test_cams = aligned
        metrics.update(_evaluate(ctx, trainer, test, test_cams, data))
    if p.refine_poses:
        placed = []
        if p.place_unplaced and data.has("unplaced"):
            reference = metrics.get("psnr_test_per_view") or _training_view_psnrs(trainer, train)
            placed, metrics["pose_refinement"]["unplaced"] = _place_unplaced(
                ctx, trainer, data, stage, box, reference, metres_per_unit)
        _write_refined_poses(ctx, trainer, train, doc, placed)
        if "unplaced" in metrics["pose_refinement"]:
            metrics["pose_refinement"].update(_errors_with_placed(
                data, trainer, train, placed, len(train.c2w) + metrics["pose_refinement"]["unplaced"]["given"],
                metres_per_unit))
    elif data.has("unplaced"):
        ctx.warn(f"stage {stage} left out views with first guesses of their poses ({data.relative('unplaced')}); they are "
                 "placed by the field only with refine_poses = true")
    metrics["health"] = _health(trainer, metrics, metres_per_unit)
    for warning in metrics["health"]["warnings"]:
        ctx.warn(warning)
    ctx.write_metrics(metrics)


def _refined_poses(trainer, train, data: _Dataset, metres_per_unit: float) -> dict:
    """How far refinement moved the training views; with the scene's ground truth beside the
    images, their errors before and after."""
    refined = trainer.refined_c2w()
    given = np.asarray(train.c2w, np.float64)
    out = {"moved": _pose_differences(refined, given, metres_per_unit)}
    if trainer.cfg.refine_focal:
        out["focal_scale"] = trainer.poses.focal_scale()
    out.update(_errors_against_truth(data, "train_views", given, refined, metres_per_unit))
    return out


def _write_refined_poses(ctx, trainer, train, doc: dict, placed: list) -> None:
    """transforms.json of the training views with their refined poses (file paths as the input's
    transforms_train.json gives them, relative to that stage's folder), then the left-out views
    the field placed (`placed`: (camera, file path, truth) of each), marked so."""
    from pipeline.cameras import Camera
    from pipeline.formats.transforms import write_transforms

    h, w = train.images.shape[1:3]
    cams = [Camera(w, h, *map(float, intr), c2w) for intr, c2w in zip(trainer.refined_intrinsics(),
                                                                        trainer.refined_c2w())]
    extra = {k: v for k, v in doc.items() if k in ("aabb", "metres_per_unit", "world")}
    files = [f["file_path"] for f in doc["frames"]]
    frame_extra = [{} for _ in cams] + [{"placed": "by the field"} for _ in placed]
    write_transforms(ctx.out / "transforms.json", cams + [c for c, _, _ in placed], files + [f for _, f, _ in placed],
                     dict(extra, poses="refined in training"), frame_extra)
    for k, cam in enumerate(cams + [c for c, _, _ in placed]):
        ctx.log.camera(f"world/refined_cameras/{k:04d}", cam, static=True)


def _training_view_psnrs(trainer, train, count: int = 4) -> list[float]:
    """PSNR of up to `count` training views, spread over them, rendered at their refined poses."""
    from pipeline.nerf.evaluation import psnr

    n, h, w = train.images.shape[:3]
    c2w, intrinsics = trainer.refined_c2w(), trainer.refined_intrinsics()
    out = []
    for k in np.unique(np.linspace(0, n - 1, min(count, n)).round().astype(int)):
        rgb, _, _ = trainer.render_view(c2w[k], intrinsics[k], w, h)
        out.append(psnr(rgb, _on_white(train.images[k], None if train.alpha is None else train.alpha[k])))
    return out


def _place_unplaced(ctx, trainer, data: _Dataset, stage: str, box: np.ndarray, reference: list[float],
                    metres_per_unit: float) -> tuple[list, dict]:
    """The views of the input's transforms_unplaced.json placed by the frozen field: every first
    guess of a view fitted to its image (Trainer.align_views, PLACE_STEPS at PLACE_LR), the best
    fit kept where its PSNR is within PLACE_MARGIN_DB of the median of `reference` (PSNRs of
    views whose poses are known). Returns ((camera, file path, true camera or None) of each
    placed view, the record of every view: its calibration's reason, its best PSNR, whether
    placed, and its errors against the scene's truth where known)."""
    from pipeline.cameras import Camera
    from pipeline.formats.transforms import camera_problem, read_transforms
    from pipeline.nerf.evaluation import psnr
    from pipeline.nerf.trainer import Views

    shown = data.shown("unplaced")
    try:
        cams, files, doc = read_transforms(data.path("unplaced"))
    except (OSError, ValueError) as e:
        raise UserError(f"train: {shown}: cannot read it ({e})") from None
    truth = data.true_cameras("unplaced")
    images, c2w, intrinsics, owner = [], [], [], []
    for k, (cam, f, frame) in enumerate(zip(cams, files, doc["frames"])):
        image = _read_image(f, cam, data.relative("unplaced"))[0] if f.is_file() else None
        if image is None:
            continue
        if image.shape[2] == 4:
            image = _on_white(image[..., :3], image[..., 3])
        for guess in frame.get("guesses") or [cam.c2w.tolist()]:
            candidate = cam.with_pose(np.asarray(guess, np.float64))
            if camera_problem(candidate, box) is None:
                images.append(image)
                c2w.append(candidate.c2w)
                intrinsics.append([cam.fx, cam.fy, cam.cx, cam.cy])
                owner.append(k)
    fitted, fitted_intrinsics, scores = [], [], []
    if images:
        with ctx.progress(1, f"placing {len(cams)} left-out view(s) by the field") as bar:
            fitted, fitted_intrinsics = trainer.align_views(
                Views(np.stack(images), np.stack(c2w).astype(np.float32), np.array(intrinsics, np.float32)),
                PLACE_STEPS, PLACE_LR)
            h, w = images[0].shape[:2]
            scores = [psnr(trainer.render_view(pose, intr, w, h)[0], image)
                      for pose, intr, image in zip(fitted, fitted_intrinsics, images)]
            bar.advance()
    bar_psnr = float(np.median(reference)) - PLACE_MARGIN_DB
    placed, records = [], []
    for k, (cam, frame) in enumerate(zip(cams, doc["frames"])):
        rec = {"file": frame["file_path"], "calibration": frame.get("reason", "")}
        mine = [j for j, o in enumerate(owner) if o == k]
        if not mine:
            rec.update(placed=False, reason="no usable first guess of its pose, or its image is unreadable")
        else:
            best = max(mine, key=lambda j: scores[j])
            rec["psnr"] = float(scores[best])
            camera = Camera(cam.width, cam.height, *map(float, fitted_intrinsics[best]), fitted[best])
            if scores[best] >= bar_psnr:
                rec["placed"] = True
                placed.append((camera, frame["file_path"], truth[k]))
            else:
                rec.update(placed=False, reason=f"its best fit scores {scores[best]:.1f} dB, under the "
                                                f"{bar_psnr:.1f} dB of the views whose poses are known less "
                                                f"{PLACE_MARGIN_DB:g} dB")
            if truth[k] is not None:
                rec.update({f"error_{key}": value for key, value in
                            _pose_differences([camera.c2w], [truth[k].c2w], metres_per_unit).items()
                            if key.endswith("median")})
        records.append(rec)
    left = [r for r in records if not r["placed"]]
    if left:
        ctx.warn(f"{len(left)} left-out view(s) not placed by the field, left without poses: "
                 + "; ".join(f"{r['file']} ({r['reason']})" for r in left[:3]))
    return placed, {"given": len(cams), "placed": len(placed), "reference_psnr_median": float(np.median(reference)),
                    "views": records}


def _errors_with_placed(data: _Dataset, trainer, train, placed: list, given: int, metres_per_unit: float) -> dict:
    """How many training views now have poses (refined, or placed by the field) of the `given`
    ones (those calibrate placed and those it handed on with guesses), and their errors together
    against the scene's truth where known (error_after_with_placed)."""
    poses = list(trainer.refined_c2w()) + [c.c2w for c, _, _ in placed]
    truths = data.true_cameras("train_views")[:len(train.c2w)] + [t for _, _, t in placed]
    idx = [k for k, t in enumerate(truths) if t is not None]
    out = {"views_placed": len(poses), "views_to_place": given}
    if idx:
        out["error_after_with_placed"] = _pose_differences([poses[k] for k in idx], [truths[k].c2w for k in idx],
                                                           metres_per_unit)
    return out


FLOOR_WARNING = 0.95
"""Share of the box's floor plan the table must cover (pipeline/nerf/health.py) before the run
is flagged: a failing training seed left 19 % of it out, the good ones none."""

SPREAD_WARNING = 5.0
"""Held-out PSNR of the worst view this many dB or more under the median view's: part of the
scene is wrong from some directions. The failing seed's lowest views score 15.7-18.0 dB against
26.4 (10.6 dB under); the defaults' good runs on two layouts stay within 0.2-3.5 dB, a hard
view of a tall clutter included (benchmarks/history/training.md, "Training over seeds")."""


def _health(trainer, metrics: dict, metres_per_unit: float) -> dict:
    """Signs of a failed training that the training loss does not show: a table with holes in
    it (where the box's floor is opaque), and held-out views far worse than the rest."""
    from pipeline.nerf.health import floor_coverage, footprint

    density, m = trainer.density_grid.to_numpy(), 15.0 * metres_per_unit
    health = {"floor_coverage": floor_coverage(density, trainer.box, m, 0.02 / metres_per_unit),
              "footprint": footprint(density, trainer.box, m, 0.025 / metres_per_unit), "warnings": []}
    if trainer.cfg.opaque_floor and health["floor_coverage"] < FLOOR_WARNING:
        health["warnings"].append(
            f"the table covers only {100 * health['floor_coverage']:.0f} % of the scene box's floor: the NeRF has "
            "left part of it out (and floats something above it), or the box's floor reaches past the table. "
            "Training again with another seed (train's `seed`) usually clears the first")
    views = metrics.get("psnr_test_per_view") or []
    if len(views) >= 3:
        spread = float(np.median(views) - np.min(views))
        health["psnr_test_spread_db"] = spread
        if spread >= SPREAD_WARNING:
            health["warnings"].append(
                f"held-out view {int(np.argmin(views))} scores {np.min(views):.1f} dB against a median of "
                f"{np.median(views):.1f} dB: part of the scene is wrong from some directions (floaters)")
    return health


def _load_views(path: Path, shown: str | None = None, box: np.ndarray | None = None, need_box: bool = False,
                allow_empty: bool = False):
    """(views, document, cameras) of a transforms file, every frame checked first: its camera
    (intrinsics, a rigid pose, not absurdly far from the scene box `box` or the file's own) and
    its image. Messages name the file as `shown` (default: its path) and the frame by index and
    file_path as written. With `allow_empty`, a file of no frames gives (None, document, [])."""
    from pipeline.formats.transforms import camera_problem, frame_label, read_transforms
    from pipeline.nerf.trainer import Views

    shown = shown or str(path)
    try:
        cams, files, doc = read_transforms(path)
    except OSError as e:
        raise UserError(f"train: {shown}: cannot read it ({e.strerror or e})") from None
    except ValueError as e:  # JSONDecodeError included
        raise UserError(f"train: {shown}: not a transforms file ({str(e).replace(str(path) + ': ', '')})") from None
    if not cams:
        if allow_empty:
            return None, doc, []
        raise UserError(f"train: {shown} lists no frames")
    box = usable_box(doc) if box is None else box
    if need_box and box is None:
        raise UserError(f"train: {shown} has no usable 'aabb' (the scene box): add \"aabb\": [[xmin, ymin, zmin], "
                        "[xmax, ymax, zmax]] in the poses' units to the dataset's transforms file (the calibrate "
                        "stage passes it on)")
    labels = [frame_label(i, f["file_path"]) for i, f in enumerate(doc["frames"])]
    for label, cam in zip(labels, cams):
        problem = camera_problem(cam, box)
        if problem:
            raise UserError(f"train: {shown}: {label}: {problem}")
    images = []
    for label, cam, f in zip(labels, cams, files):
        if not f.is_file():
            raise UserError(f"train: {shown}: {label}: image not found")
        img, problem = _read_image(f, cam, path.name)
        if problem:
            raise UserError(f"train: {shown}: {label}: {problem}")
        images.append(img)
    if len({im.shape for im in images}) != 1:
        raise UserError(f"train: the images of {shown} differ in size or channels (all RGB, or all RGBA)")
    stack = np.stack(images)
    views = Views(stack[..., :3], np.stack([c.c2w for c in cams]).astype(np.float32),
                  np.array([[c.fx, c.fy, c.cx, c.cy] for c in cams], np.float32),
                  stack[..., 3] if stack.shape[-1] == 4 else None)
    return views, doc, cams


def _on_white(rgb: np.ndarray, alpha: np.ndarray | None) -> np.ndarray:
    """An image (h, w, 3) as the trainer renders it: a cut-out (alpha (h, w)) on white, else as it is."""
    return rgb if alpha is None else rgb * alpha[..., None] + (1.0 - alpha[..., None])


def _read_image(f: Path, cam, listed_in: str) -> tuple[np.ndarray | None, str | None]:
    """(image (h, w, 3 or 4) float32 RGB(A) in [0, 1], None), or (None, what is wrong with it);
    `cam` is its camera as the file `listed_in` gives it."""
    import cv2

    img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None, "unreadable image"
    if (img.shape[1], img.shape[0]) != (cam.width, cam.height):
        return None, f"{f.name} is {img.shape[1]}x{img.shape[0]} but its camera in {listed_in} is {cam.width}x{cam.height}"
    if img.dtype not in (np.uint8, np.uint16):
        return None, f"{img.dtype} pixels; expected 8- or 16-bit"
    img = img.astype(np.float32) / np.iinfo(img.dtype).max
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return np.concatenate([img[..., 2::-1], img[..., 3:]], axis=2), None  # BGR(A) -> RGB(A)


def _model(trainer, fcfg, tcfg, it: int, metres_per_unit: float) -> dict:
    state = trainer.state()
    state["config"] = np.array(json.dumps({"field": asdict(fcfg), "train": asdict(tcfg), "iteration": it,
                                           "density": "sigma = exp(raw), per world unit",
                                           "metres_per_unit": float(metres_per_unit)}))
    return state


def _check_finite(trainer, it: int) -> None:
    for name, arr in trainer.params.items():
        if not np.all(np.isfinite(arr.to_numpy())):
            raise UserError(f"train: parameter {name} holds NaN or Inf at step {it}")


def _preview(ctx, trainer, test, cams, it: int) -> None:
    cam = cams[0]
    scale = 4
    w, h = max(cam.width // scale, 8), max(cam.height // scale, 8)
    intr = np.array([cam.fx / scale, cam.fy / scale, cam.cx / scale, cam.cy / scale])
    rgb, _, _ = trainer.render_view(cam.c2w, intr, w, h)
    ctx.log.image("preview", (np.clip(rgb, 0, 1) * 255).astype(np.uint8))


def _pose_differences(a, b, metres_per_unit: float) -> dict:
    """Median and largest rotation (degrees) and move (mm) between paired camera-to-world poses."""
    from pipeline.calibration.rigid import pose_errors

    rot, dist = pose_errors(a, b)
    mm = 1000 * metres_per_unit * dist
    return {"rotation_deg_median": float(np.median(rot)), "rotation_deg_max": float(np.max(rot)),
            "translation_mm_median": float(np.median(mm)), "translation_mm_max": float(np.max(mm))}


def _errors_against_truth(data: _Dataset, views: str, before, after, metres_per_unit: float) -> dict:
    """error_before and error_after: the poses `before` and `after` of the first views of the
    dataset's artifact `views` against their true cameras, where a scene input knows them (none
    otherwise)."""
    truth = data.true_cameras(views)[:len(before)]
    idx = [k for k, t in enumerate(truth) if t is not None]
    if not idx:
        return {}
    true = [truth[k].c2w for k in idx]
    out = {"error_before": _pose_differences([before[k] for k in idx], true, metres_per_unit),
           "error_after": _pose_differences([after[k] for k in idx], true, metres_per_unit)}
    if len(idx) >= 3:
        for name, poses in (("before", before), ("after", after)):
            moved, scale = _similar_to(np.array([poses[k] for k in idx]), np.array(true))
            out[f"error_{name}_similarity"] = dict(_pose_differences(moved, true, metres_per_unit), scale=scale)
    return out


def _similar_to(c2w: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, float]:
    """Camera-to-world poses `c2w` moved by the similarity that best maps their centres onto
    those of `true` (BARF's pose error is measured after it), and that similarity's scale: what
    is left are the errors of the cameras against each other, not of the frame they share (whose
    scale only the calibration's board can tell; a NeRF cannot)."""
    from pipeline.calibration.rigid import moved_by_similarity, similarity

    scale, rot, shift = similarity(c2w[:, :3, 3], true[:, :3, 3])
    return moved_by_similarity(c2w, scale, rot, shift), float(scale)


class _Dataset:
    """The train stage's input views, read through what its inputs declare: the first input
    that declares training views (a scene or calibrate stage, or a user's kind) gives them; the
    first that declares true cameras (that input itself when it is a scene, or a scene listed
    after it) gives the truth they are scored against."""

    def __init__(self, views, truth):
        self.views = views
        self.truth = truth
        self.name = views.name

    @staticmethod
    def of(ctx) -> "_Dataset":
        if not ctx.input_names:
            raise UserError("train: needs an input stage that declares training views (a scene or calibrate stage)")
        views = ctx.providers("train_views")
        if not views:
            from pipeline.engine.artifacts import listed

            raise UserError(f"train: no input declares training views; list a scene or calibrate stage "
                            f"(inputs: {listed(ctx.upstream())})")
        truth = ctx.providers("true_cameras")
        return _Dataset(views[0], truth[0] if truth else None)

    def has(self, artifact: str) -> bool:
        return self.views.has(artifact)

    def path(self, artifact: str) -> Path:
        return self.views.path(artifact)

    def relative(self, artifact: str) -> str:
        return self.views.relative(artifact)

    def shown(self, artifact: str) -> str:
        """The artifact as messages name it: its file and its stage."""
        return f"{self.views.relative(artifact)} (from stage {self.name})"

    def _sources(self, files: list[Path]) -> list[Path]:
        """Where each image file came from: a calibrate stage's report lists the scene images it
        linked its own from."""
        written = {}
        if self.views.declares("report") and self.views.has("report"):
            report = self.views.read("report")
            written = {w["image"]: w["source"] for w in report.get("written", [])} if isinstance(report, dict) else {}
        folder = self.views.folder
        out = []
        for f in files:
            rel = f.relative_to(folder).as_posix() if f.is_relative_to(folder) else None
            out.append(Path(os.path.realpath(written[rel] if rel in written else f)))
        return out

    def true_cameras(self, artifact: str) -> list:
        """The true camera of each view of the artifact `artifact` (a transforms file), or None
        for a view the truth does not know (every view, without a scene input)."""
        from pipeline.formats.transforms import cameras_by_image, read_transforms

        _, files, _ = read_transforms(self.path(artifact))
        if self.truth is None:
            return [None] * len(files)
        truth = {Path(os.path.realpath(k)): v for k, v in cameras_by_image(self.truth.path("true_cameras")).items()}
        return [truth.get(src) for src in self._sources(files)]

    def test_depths(self) -> dict:
        """Held-out view k -> (first-surface depth, opaque depth) where the scene input holds its
        true depth (by the stem of the image it came from)."""
        if self.truth is None or not self.has("test_views"):
            return {}
        from pipeline.formats.transforms import read_transforms

        _, files, _ = read_transforms(self.path("test_views"))
        found = {}
        for k, src in enumerate(self._sources(files)):
            view = src.stem
            if self.truth.has("view_depth", view=view) and self.truth.has("view_depth_opaque", view=view):
                found[k] = (self.truth.read("view_depth", view=view), self.truth.read("view_depth_opaque", view=view))
        return found


def _subset(views, n: int):
    from pipeline.nerf.trainer import Views

    return Views(views.images[:n], views.c2w[:n], views.intrinsics[:n],
                 None if views.alpha is None else views.alpha[:n])


def _test_alignment(given_cams, aligned_cams, data: _Dataset, metres_per_unit: float) -> dict:
    """How far test-time alignment moved the held-out views, and their errors against the scene's
    truth before and after where it is known."""
    given = [c.c2w for c in given_cams]
    aligned = [c.c2w for c in aligned_cams]
    out = {"moved": _pose_differences(aligned, given, metres_per_unit)}
    out.update(_errors_against_truth(data, "test_views", given, aligned, metres_per_unit))
    return out


def _evaluate(ctx, trainer, test, cams, data: _Dataset, write: bool = True) -> dict:
    """PSNR and SSIM on held-out views (the cameras `cams`, the first of `test`'s views), and
    expected-depth error on opaque surfaces where a scene input holds the views' true depths;
    the renders go to test/ unless not `write`."""
    import cv2

    from pipeline.nerf.evaluation import expected_z_depth, opaque_depth_errors, psnr, ssim

    out = OUTPUTS.path(ctx.out, "test_renders")
    if write:
        out.mkdir()
    psnrs, ssims, depth_errors = [], [], []
    gt = data.test_depths() if write else {}
    for k in range(len(cams)):
        cam = cams[k]
        intr = np.array([cam.fx, cam.fy, cam.cx, cam.cy])
        rgb, dist, opacity = trainer.render_view(cam.c2w, intr, cam.width, cam.height)
        reference = _on_white(test.images[k], None if test.alpha is None else test.alpha[k])
        psnrs.append(psnr(rgb, reference))
        if not write:
            continue
        ssims.append(ssim(rgb, reference))
        rgb8 = (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8)
        cv2.imwrite(str(out / f"{k:03d}.png"), rgb8[..., ::-1])
        ctx.log.set_time("test_view", k)
        ctx.log.image("test/render", rgb8)
        truth = gt.get(k)
        if truth is not None:
            first, opaque = truth
            z = expected_z_depth(dist, opacity, intr, cam.width, cam.height)
            depth_errors.append(opaque_depth_errors(z, opacity, first, opaque))
    metrics = {"test_views": len(psnrs), "psnr_test": float(np.mean(psnrs)), "psnr_test_per_view": psnrs}
    if not write:
        return metrics
    metrics.update({"ssim_test": float(np.mean(ssims)), "ssim_test_per_view": ssims})
    e = np.concatenate(depth_errors) if depth_errors else np.zeros(0)
    if e.size:
        metrics["expected_depth_error_opaque_median_mm"] = float(1000 * np.median(e))
    return metrics


