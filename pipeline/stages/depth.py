"""Depth maps of the trained NeRF for a depth camera, by Taichi ray marching: NeRF's expected
depth (`vanilla`), Dex-NeRF's transparency-aware `threshold` depth (the first point where the
raw density exceeds m, the paper's m = 15 per metre) and the `median` depth.

Inputs: a train stage (its model.npz or a checkpoint) and, optionally, the scene stage: when the
render camera is the scene's depth sensor, the sensor's own depth is copied as the `sensor`
method, the true first surface as `truth` (its files alike, for pictures), and every method is
scored against it. Writes, per method,
METHOD.npy (float32 z-depth in metres, NaN holes), METHOD_mm.png (16-bit millimetres, 0 = hole),
METHOD_color.png and METHOD.ply (the world-frame point cloud); camera.json, comparison.png
(the methods and the truth side by side) and metrics.json.
"""

from __future__ import annotations

import json
import time
import zipfile
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np

from pipeline.engine.artifacts import Artifact, Input, Outputs, read_json, read_npy
from pipeline.engine.errors import UserError
from pipeline.engine.params import NonNegativeFloat, ParamError, PositiveFloat, Range

METHODS = ("vanilla", "threshold", "median")


@dataclass
class RenderCamera:
    width: Annotated[int, Range(1, 8192)] = 516
    """Image width, pixels (Dex-Net 4.0's PhoXi S: 516 x 386)."""
    height: Annotated[int, Range(1, 8192)] = 386
    """Image height, pixels."""
    fx: PositiveFloat = 552.5
    """Horizontal focal length, pixels."""
    fy: PositiveFloat = 552.5
    """Vertical focal length, pixels."""
    cx: NonNegativeFloat = 256.0
    """Principal point's column, pixels, with pixel centres at +0.5 (the PhoXi S's)."""
    cy: NonNegativeFloat = 192.25
    """Principal point's row, pixels."""
    eye: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.7])
    """Camera position, metres (the PhoXi S 0.7 m above the table)."""
    target: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """The point it looks at."""

    def check_params(self) -> None:
        for key, size, side in (("cx", self.width, "width"), ("cy", self.height, "height")):
            if getattr(self, key) > size:
                raise ParamError(key, f"expected a principal point within the image ({side} {size} pixels), "
                                      f"got {getattr(self, key):g}")
        for key in ("eye", "target"):
            if len(getattr(self, key)) != 3:
                raise ParamError(key, f"expected an array of 3 numbers, got {len(getattr(self, key))}")
        if np.allclose(self.eye, self.target):
            raise ParamError("target", "expected a point other than the camera's eye")


@dataclass
class Params:
    checkpoint: Annotated[int, Range(0, 10_000_000)] = 0
    """A training checkpoint's iteration, in place of the final model (0: the final model), so
    that a matrix can sweep training time."""
    methods: list[Literal["vanilla", "threshold", "median"]] = field(default_factory=lambda: list(METHODS))
    """Depths to render: vanilla, threshold, median."""
    threshold: PositiveFloat = 15.0
    """m, per metre of world space: the threshold depth is where sigma first exceeds it (the
    paper's sweep: 1, 5, 15, 150, 500)."""
    step: Annotated[float, Range(0, 0.002, lo_open=True)] = 0.001
    """Marching step, metres (at most 0.002)."""
    refine: Annotated[int, Range(0, 30)] = 6
    """Bisections that place the threshold crossing between two samples."""
    min_opacity: Annotated[float, Range(0, 1, lo_open=True)] = 0.5
    """Vanilla depth only where the accumulated opacity reaches this (NaN elsewhere)."""
    camera: RenderCamera = field(default_factory=RenderCamera)
    """The render camera (default: the PhoXi S looking down from 0.7 m)."""

    def check_params(self) -> None:
        if not self.methods:
            raise ParamError("methods", f"expected at least one of {', '.join(METHODS)}")


def _rendered(method: str):
    return lambda p: method in p.methods


def _each_method(p) -> list[dict]:
    return [{"method": m} for m in p.methods]


OUTPUTS = Outputs(
    vanilla=Artifact("vanilla.npy", "NeRF's expected depth (float32 z-depth, metres, NaN holes)", read=read_npy,
                     when=_rendered("vanilla"), camera="camera"),
    threshold=Artifact("threshold.npy", "Dex-NeRF's threshold depth (float32 z-depth, metres, NaN holes)",
                       read=read_npy, when=_rendered("threshold"), camera="camera"),
    median=Artifact("median.npy", "the median depth (float32 z-depth, metres, NaN holes)", read=read_npy,
                    when=_rendered("median"), camera="camera"),
    sensor=Artifact("sensor.npy", "the scene sensor's own depth, when the camera is the scene's sensor",
                    read=read_npy, optional=True, camera="camera"),
    truth=Artifact("truth.npy", "the scene's true first surface, when the camera is the scene's sensor",
                   read=read_npy, optional=True, camera="camera"),
    camera=Artifact("camera.json", "the render camera", read=read_json),
    color=Artifact("{method}_color.png", "a method's depth in false colour", each=_each_method),
    millimetres=Artifact("{method}_mm.png", "a method's depth as 16-bit millimetres (0: hole)", each=_each_method),
    points=Artifact("{method}.ply", "a method's world-frame point cloud", each=_each_method),
    comparison=Artifact("comparison.png", "the methods and the truth side by side, with their errors",
                        optional=True),
    metrics=Artifact("metrics.json", "each method's holes and errors against the truth", read=read_json),
)


def check_inputs(p: Params, upstream) -> None:
    """A NeRF among the inputs, and the threshold m above every input train stage's occupancy
    threshold: the grid it trains with skips space of density under that, where the threshold
    depth would find nothing."""
    from pipeline.engine.artifacts import declaring, listed

    if not declaring(upstream, "model"):
        raise ParamError("inputs", f"expected a train stage among the inputs; got {listed(upstream)}")
    for stage in upstream:
        if stage.kind == "train" and stage.params.occupancy_threshold >= p.threshold:
            raise ParamError("threshold", f"expected m above the occupancy_threshold = "
                                          f"{stage.params.occupancy_threshold:g} of train stage {stage.name} (its "
                                          f"occupancy grid skips space of lower density), got {p.threshold:g}")


def resources(p: Params, device: str) -> dict[str, float]:
    """What a task of this stage asks a Ray cluster for (`--executor ray`): a GPU when the
    pipeline's device is cuda (ray marching on it), else one CPU."""
    return {"num_cpus": 1, "num_gpus": 1} if device == "cuda" else {"num_cpus": 1}


def run(ctx, p: Params) -> None:
    from pipeline.cameras import Camera, look_at
    from pipeline.nerf.depth_renderer import DensityModel, DepthConfig, DepthRenderer, ModelError
    from pipeline.nerf.taichi_device import init_taichi

    bad = [m for m in p.methods if m not in METHODS]
    if bad or not p.methods:
        raise UserError(f"depth: methods = {p.methods}; choose from {', '.join(METHODS)}")
    cfg = DepthConfig(threshold=p.threshold, step=p.step, refine=p.refine, min_opacity=p.min_opacity)
    try:
        cfg.check()
    except ValueError as e:
        raise UserError(f"depth: {e}") from None
    c = p.camera
    if c.width < 1 or c.height < 1 or c.fx <= 0 or c.fy <= 0:
        raise UserError(f"depth: camera {c.width} x {c.height}, fx = {c.fx}, fy = {c.fy}: sizes and focal "
                        "lengths must be positive")
    if np.allclose(c.eye, c.target):
        raise UserError("depth: camera eye and target are the same point")
    camera = Camera(c.width, c.height, c.fx, c.fy, c.cx, c.cy, look_at(c.eye, c.target))

    if p.checkpoint < 0:
        raise UserError(f"depth: checkpoint = {p.checkpoint}; expected an iteration (0: the final model)")
    trained, artifact, scene = _find_inputs(ctx, p)
    model_file = trained.path(artifact, iteration=p.checkpoint)
    try:
        model = DensityModel.load(model_file)
    except (ModelError, OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise UserError(f"depth: {model_file} is not a usable NeRF model ({e})") from None
    arch = init_taichi(ctx.device, ctx.seed, "depth")
    started = time.perf_counter()
    renderer = DepthRenderer(model, cfg)
    ctx.timings["occupancy grid"] = time.perf_counter() - started
    # The camera is placed in metres; the field lives in its own world units.
    pose = camera.c2w.copy()
    pose[:3, 3] /= model.metres_per_unit
    in_units = camera.with_pose(pose)
    started = time.perf_counter()
    rendered = renderer.render(in_units)
    # Compile (or Taichi's cache) included; benchmarks/depth_render.py times the warm kernel.
    ctx.timings["render (all methods, one image, compile included)"] = time.perf_counter() - started

    depths = {m: rendered[m].astype(np.float32) for m in p.methods}
    truth = _scene_truth(scene, camera) if scene is not None else None
    if truth is not None and truth.get("sensor") is not None:
        depths["sensor"] = truth["sensor"]
    if truth is not None:  # the truth beside the methods, drawn alike (not a method: not scored)
        depths["truth"] = truth["first"].astype(np.float32)
    (ctx.out / "camera.json").write_text(json.dumps(camera.to_json(), indent=1))
    np.save(ctx.out / "opacity.npy", rendered["opacity"].astype(np.float32))
    metrics = {"device": arch, "threshold_per_metre": p.threshold, "step_m": p.step,
               "occupied_fraction": renderer.occupied_fraction, "model": trained.relative(artifact, iteration=p.checkpoint),
               "ground_truth": "the scene's sensor view" if truth is not None else None, "methods": {}}
    lo, hi = _depth_range(depths, truth)
    _write_maps(ctx, camera, depths, lo, hi)
    for name, d in depths.items():
        if name == "truth":
            continue
        m = {"hole_fraction_image": float(np.isnan(d).mean())}
        if truth is not None:
            from pipeline.nerf.depth_errors import depth_errors

            m.update(depth_errors(d, truth["first"], truth["opaque"]))
        metrics["methods"][name] = m
    _comparison(ctx, depths, truth, lo, hi)
    ctx.write_metrics(metrics)


def _find_inputs(ctx, p: Params) -> tuple[Input, str, Input | None]:
    """(the train input, the name of its model artifact to read, the scene input or None): the
    input that declares a NeRF model and the one that declares the scene's sensor view."""
    trained = ctx.provider("model", "list a train stage in `inputs`")
    if p.checkpoint:
        if not trained.has("checkpoint", iteration=p.checkpoint):
            raise UserError(f"depth: input {trained.name} has no {trained.relative('checkpoint', iteration=p.checkpoint)}"
                            "; its train stage saves it only if `checkpoints` lists that iteration")
    scenes = ctx.providers("sensor_camera")
    return trained, "checkpoint" if p.checkpoint else "model", scenes[0] if scenes else None


def _scene_truth(scene: Input, camera) -> dict | None:
    """The scene's first-surface and opaque depth (and its sensor's depth) for `camera` when
    `camera` is the scene's sensor camera; None otherwise."""
    from pipeline.cameras import Camera

    if not scene.has("sensor_camera"):
        return None
    theirs = Camera.from_json(scene.read("sensor_camera"))
    same = ((theirs.width, theirs.height) == (camera.width, camera.height)
            and np.allclose([theirs.fx, theirs.fy, theirs.cx, theirs.cy], [camera.fx, camera.fy, camera.cx, camera.cy])
            and np.allclose(theirs.c2w, camera.c2w, atol=1e-6))
    if not same:
        return None
    return {"first": scene.read("truth"), "opaque": scene.read("truth_opaque"),
            "sensor": scene.read("sensor").astype(np.float32) if scene.has("sensor") else None}


def _depth_range(depths: dict, truth: dict | None) -> tuple[float, float]:
    """One colour range for every picture: the truth's nearest to farthest surface (percentiles
    would lose a singulated object, a percent of the pixels), else the rendered depths' 1-99 %."""
    if truth is not None:
        ref = truth["first"][np.isfinite(truth["first"])]
        if ref.size:
            lo, hi = float(ref.min()), float(ref.max())
            return (lo, hi) if hi > lo else (lo - 0.01, hi + 0.01)
    ref = np.concatenate([d.ravel() for d in depths.values()])
    ref = ref[np.isfinite(ref)]
    if ref.size == 0:
        return 0.0, 1.0
    return float(np.percentile(ref, 1)), float(np.percentile(ref, 99))


def _write_maps(ctx, camera, depths: dict, lo: float, hi: float) -> None:
    import cv2

    from pipeline.formats.depth_maps import backproject, write_depth_mm_png, write_ply
    from pipeline.scenes.contact_sheet import colorize_depth

    for name, d in depths.items():
        np.save(ctx.out / f"{name}.npy", d)
        write_depth_mm_png(ctx.out / f"{name}_mm.png", d)
        rgb = colorize_depth(d, lo, hi)
        cv2.imwrite(str(ctx.out / f"{name}_color.png"), rgb[..., ::-1])
        points, idx = backproject(d, camera)
        colors = rgb.reshape(-1, 3)[idx]
        write_ply(ctx.out / f"{name}.ply", points, colors)
        ctx.log.camera(f"world/{name}", camera, depth=d, static=True)
        ctx.log.points(f"world/{name}_points", points.astype(np.float32), colors=colors, radii=0.001)


def _comparison(ctx, depths: dict, truth: dict | None, lo: float, hi: float) -> None:
    """comparison.png: sensor, vanilla, threshold, median and the truth side by side (black:
    no depth), and under them each method's error against the truth."""
    import cv2

    from pipeline.scenes.contact_sheet import colorize_depth, contact_sheet

    order = [m for m in ("sensor", "vanilla", "threshold", "median") if m in depths]
    images = [colorize_depth(depths[m], lo, hi) for m in order]
    labels = [f"{m} depth" for m in order]
    if truth is not None:
        images.append(colorize_depth(depths["truth"], lo, hi))
        labels.append("ground truth (first surface)")
        for m in order:
            err = np.abs(depths[m] - truth["first"])
            images.append(_error_image(err, np.isfinite(truth["first"])))
            labels.append(f"{m}: |error| 0-2 cm, white: hole")
    sheet = contact_sheet(images, labels, columns=len(order) + (truth is not None))
    cv2.imwrite(str(ctx.out / "comparison.png"), sheet[..., ::-1])


def _error_image(err: np.ndarray, has_truth: np.ndarray) -> np.ndarray:
    """|error| 0-2 cm as a grey ramp (black: exact), white where the truth has a surface and the
    depth none, dark blue where neither has one."""
    v = np.clip(np.nan_to_num(err, nan=0.0) / 0.02, 0, 1)
    img = (np.stack([v, v * 0.35, v * 0.1], -1) * 255).astype(np.uint8)
    img[np.isnan(err) & has_truth] = 255
    img[~has_truth] = (20, 20, 60)
    return img
