"""Synthetic transparent-object scenes, ray traced in Warp, with ground truth and a depth-sensor baseline.

Writes a NeRF dataset (images/NNNN.png, transforms.json = the train split, transforms_train.json,
transforms_test.json), ground truth under gt/ (scene.json, meshes/, collision/ (each object's
convex decomposition, for physics), depth/, depth_opaque/, mask/, transforms.json with every
view, board.json), the structured-light sensor's view under
sensor/ (depth.npy, camera.json, image.png and its ground truth) and contact_sheet.png.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Annotated, Literal

import numpy as np

from pipeline.engine.artifacts import Artifact, Outputs, read_json, read_npy
from pipeline.engine.errors import UserError
from pipeline.engine.params import (Fraction, InputPath, NonNegativeFloat, NonNegativeInt, ParamError, PositiveFloat,
                             Range)

ImageSide = Annotated[int, Range(8, 8192)]
"""An image width or height in pixels (the stage refuses fewer than 8)."""
RenderCount = Annotated[int, Range(1, 4096)]
"""Samples per pixel of a render."""


@dataclass
class ObjectSpec:
    shape: str = "wineglass"
    """A library object (wineglass, tumbler, bottle, flask, beaker, pawn, pipe_connector,
    turbine_housing, mount, tape_dispenser, safety_glasses, lion), or "file"."""
    file: InputPath | None = None
    """The mesh file (.obj, .stl, .ply, ...) when shape = "file"."""
    scale: PositiveFloat = 1.0
    """Scale that turns the mesh file's units into metres (0.001 for millimetres)."""
    material: Literal["default", "glass", "plastic", "diffuse"] = "default"
    """"default" is the library's choice: glass, or clear plastic for the tape dispenser and glasses;
    a mesh file defaults to glass."""
    color: list[Fraction] = field(default_factory=lambda: [0.7, 0.2, 0.15])
    """Linear RGB albedo of a diffuse object."""
    checker: NonNegativeFloat = 0.0
    """Checker texture size in metres on a diffuse object (0: plain colour)."""
    upright: bool = True
    """Start upright (with a random yaw); false drops it in a random orientation."""
    mass: NonNegativeFloat = 0.0
    """Mass in kg; 0 takes volume x the material's density."""

    def check_params(self) -> None:
        if not self.shape:
            raise ParamError("shape", "expected a library object's name or \"file\", got an empty string")
        if self.shape == "file" and self.file is None:
            raise ParamError("file", "expected a mesh file: shape = \"file\" needs one")
        if self.shape != "file" and self.file is not None:
            raise ParamError("file", f"expected no file for the library object {self.shape!r} (set shape = \"file\" "
                                     "to load the mesh file)")
        _vector3(self.color, "color", "linear RGB values")


@dataclass
class CameraRig:
    rig: Literal["hemisphere", "grid", "explicit"] = "hemisphere"
    """hemisphere: rings aimed at `target`; grid: the paper's workcell, grid_n x grid_n cameras on a
    grid_size square grid_height above the table; explicit: `poses`."""
    radius: PositiveFloat = 0.55
    """Hemisphere radius, metres."""
    elevations: list[Annotated[float, Range(0, 90)]] = field(default_factory=lambda: [20.0, 40.0, 60.0, 80.0])
    """Hemisphere ring elevations, degrees above the table."""
    per_ring: list[Annotated[int, Range(1, 1024)]] = field(default_factory=lambda: [16, 16, 12, 4])
    """Cameras on each ring."""
    target: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.05])
    """Where hemisphere cameras look."""
    grid_n: Annotated[int, Range(2, 13)] = 5
    """Workcell grid: cameras per side (2 to 13)."""
    grid_size: PositiveFloat = 2.0
    """Workcell grid side, metres."""
    grid_height: PositiveFloat = 1.0
    """Workcell grid height above the table, metres."""
    poses: list[dict[str, list[float | list[float]]]] = field(default_factory=list)
    """Explicit poses: tables with `eye` and `target` (and optional `up`), or `matrix` (4x4 rows)."""
    width: ImageSide = 200
    """Image width, pixels."""
    height: ImageSide = 150
    """Image height, pixels."""
    fov: Annotated[float, Range(0, 180, lo_open=True, hi_open=True)] = 50.0
    """Horizontal field of view in degrees (used when fx is 0)."""
    fx: NonNegativeFloat = 0.0
    """Focal length in pixels; 0 derives it from `fov`."""
    fy: NonNegativeFloat = 0.0
    """Vertical focal length in pixels; 0 takes fx."""
    cx: NonNegativeFloat = 0.0
    """Principal point x (pixel centres at +0.5); 0 puts it at the image centre."""
    cy: NonNegativeFloat = 0.0
    """Principal point y; 0 puts it at the image centre."""
    test_every: NonNegativeInt = 8
    """Every n-th view goes to the test split (0: no test split)."""

    def check_params(self) -> None:
        if self.rig == "hemisphere":
            if not self.elevations:
                raise ParamError("elevations", "expected at least one ring elevation for rig = \"hemisphere\"")
            if len(self.per_ring) != len(self.elevations):
                raise ParamError("per_ring", f"expected one camera count per elevation ({len(self.elevations)}), "
                                           f"got {len(self.per_ring)}")
        if self.rig == "explicit" and not self.poses:
            raise ParamError("poses", "expected at least one pose for rig = \"explicit\"")
        _vector3(self.target, "target")
        for i, pose in enumerate(self.poses):
            _check_pose(pose, f"poses[{i}]")
        if self.fy and not self.fx:
            raise ParamError("fy", "expected fx as well: fy is used only with fx (with fx = 0 both come from fov)")
        for key, size, side in (("cx", self.width, "width"), ("cy", self.height, "height")):
            if getattr(self, key) > size:
                raise ParamError(key, f"expected a principal point within the image ({side} {size} pixels; 0: the "
                                      f"centre), got {getattr(self, key):g}")


@dataclass
class SensorParams:
    enabled: bool = True
    """Render the structured-light depth camera's view (the PhoXi baseline)."""
    eye: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.7])
    """Sensor position, metres (Dex-Net's PhoXi S looks down from about 0.7 m)."""
    target: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """Where the sensor looks."""
    projector_baseline: NonNegativeFloat = 0.1
    """Projector offset along the camera's x axis, metres."""
    grazing_deg: Annotated[float, Range(0, 90)] = 75.0
    """No depth where the ray meets glass more obliquely than this, degrees from the normal."""
    highlight_radiance: NonNegativeFloat = 2.0
    """No depth where the Fresnel-weighted radiance of a light seen in glass exceeds this."""
    noise_sigma: NonNegativeFloat = 0.0003
    """Depth noise, metres."""

    def check_params(self) -> None:
        _vector3(self.eye, "eye")
        _vector3(self.target, "target")
        if np.allclose(self.eye, self.target):
            raise ParamError("target", "expected a point other than the sensor's eye")


@dataclass
class Params:
    objects: list[ObjectSpec] = field(default_factory=lambda: [
        ObjectSpec("wineglass"), ObjectSpec("bottle"), ObjectSpec("flask"), ObjectSpec("tumbler")])
    """The objects on the table."""
    object: str = ""
    """One library object by name in place of `objects` (with its defaults), so that a matrix
    can sweep objects: `matrix = { object = ["wineglass", "flask"] }`."""
    layout_seed: NonNegativeInt | None = None
    """Seed of the objects' placement and drop. Unset: from the pipeline seed and the stage's
    name, so each instance of a sweep drops its own way; set it to keep one arrangement across a
    sweep (one light against an array, camera grids)."""
    layout: Literal["singulated", "clutter", "pile", "packed"] = "clutter"
    """singulated: apart from each other (one object: at the centre); clutter: dropped together,
    some standing; pile: dropped together, all in random orientations; packed: standing side by
    side (pile and packed are VGN's clutter-removal layouts)."""
    lights: Literal["single", "array"] = "array"
    """One overhead panel, or light_grid x light_grid panels with the same total power."""
    light_grid: Annotated[int, Range(1, 32)] = 5
    """Panels per side of the array (the paper uses 5)."""
    light_height: PositiveFloat = 1.2
    """Height of the lights above the table, metres."""
    light_radiance: NonNegativeFloat = 30.0
    """Radiance of the single panel; the array's panels share its power."""
    environment: NonNegativeFloat = 0.25
    """Brightness of the surrounding room seen in reflections."""
    cameras: CameraRig = field(default_factory=CameraRig)
    """The training and test cameras."""
    spp: RenderCount = 4
    """Samples per pixel (stratified) of the training views."""
    test_spp: RenderCount = 16
    """Samples per pixel of the held-out test views: less render noise, so that a NeRF's
    test PSNR measures the NeRF rather than the noise of 4-sample renders."""
    max_bounces: Annotated[int, Range(1, 64)] = 8
    """Interfaces and bounces a path may take (glass needs at least 4 to be seen through)."""
    light_samples: Annotated[int, Range(1, 256)] = 4
    """Light samples at each surface the camera sees directly."""
    exposure: PositiveFloat = 1.0
    """Scale from radiance to image brightness before the sRGB curve."""
    sensor: SensorParams = field(default_factory=SensorParams)
    """The structured-light depth camera (the PhoXi baseline)."""
    board_half: Annotated[float, Range(0, 1, lo_open=True)] = 0.3
    """Half the side of the printed ArUco board, metres."""
    table_half: Annotated[float, Range(0, 10, lo_open=True)] = 0.4
    """Half the side of the square table top, metres. Beyond it lies the room, seen only far
    away, so a NeRF's box can hold the whole table and treat the rest as an environment."""
    board_marker: PositiveFloat = 0.09
    """Side of each ArUco marker, metres (16 markers ring the board's 36 cm work area)."""

    def check_params(self) -> None:
        if not self.object and not self.objects:
            raise ParamError("objects", "expected at least one object (or `object`, a library object's name)")
        if len(self.objects) > 255:
            raise ParamError("objects", f"expected at most 255 objects (the masks store ids in 8 bits), "
                                      f"got {len(self.objects)}")
        if self.board_half > self.table_half:
            raise ParamError("board_half", f"expected a board within the table (table_half = {self.table_half:g}), "
                                         f"got {self.board_half:g}")
        slot = 2 * self.board_half / 5  # the board's 5 x 5 slots, markers in the outer ring
        if self.board_marker >= slot:
            raise ParamError("board_marker", f"expected a marker smaller than its slot on the board (2 x board_half / "
                                           f"5 = {slot:g} m), got {self.board_marker:g}")


def _vector3(values: list, key: str, what: str = "numbers") -> None:
    if len(values) != 3:
        raise ParamError(key, f"expected an array of 3 {what}, got {len(values)}")


def _check_pose(pose: dict, key: str) -> None:
    """An explicit camera pose: `eye` and `target` (and optional `up`), 3 numbers each, or `matrix`,
    a rigid 4x4 camera-to-world given as 4 rows of 4 numbers."""
    for name in pose:
        if name not in ("eye", "target", "up", "matrix"):
            raise ParamError(f"{key}.{name}", "unknown pose key; expected eye, target and up, or matrix")
    if "matrix" in pose:
        if len(pose) > 1:
            raise ParamError(key, "expected either `matrix` or `eye` and `target`, not both")
        rows = pose["matrix"]
        if len(rows) != 4 or not all(isinstance(r, list) and len(r) == 4 for r in rows):
            raise ParamError(f"{key}.matrix", "expected 4 rows of 4 numbers (a camera-to-world matrix)")
        from pipeline.cameras import rigid_problem

        problem = rigid_problem(rows)
        if problem:
            raise ParamError(f"{key}.matrix", f"expected a rigid camera-to-world matrix; this one {problem}")
        return
    for name in ("eye", "target", "up"):
        if name not in pose:
            if name == "up":
                continue
            raise ParamError(key, f"expected `eye` and `target` (or `matrix`); no `{name}`")
        v = pose[name]
        if len(v) != 3 or not all(isinstance(x, float) for x in v):
            raise ParamError(f"{key}.{name}", f"expected an array of 3 numbers, got {len(v)} values")
    if np.allclose(pose["eye"], pose["target"]):
        raise ParamError(f"{key}.target", "expected a point other than the eye")
    if "up" in pose and not np.any(pose["up"]):
        raise ParamError(f"{key}.up", "expected a direction, got the zero vector")


def _sensor(p) -> bool:
    return p.sensor.enabled


OUTPUTS = Outputs(
    views=Artifact("transforms.json", "the training views' cameras and images (a NeRF dataset)"),
    train_views=Artifact("transforms_train.json", "the training views' cameras and images"),
    test_views=Artifact("transforms_test.json", "the held-out views' cameras and images"),
    images=Artifact("images", "every view's image, NNNN.png"),
    ground_truth=Artifact("gt", "the scene's ground truth: scene.json, meshes/, collision/, depth/, board.json"),
    scene=Artifact("gt/scene.json", "the objects (meshes, poses, masses, materials), the table and the lights",
                   read=read_json),
    true_cameras=Artifact("gt/transforms.json", "every view's true camera"),
    board=Artifact("gt/board.json", "the ArUco board's markers and their world corners"),
    # One per view, named by its image's stem (0007): not checked one by one after the run.
    view_depth=Artifact("gt/depth/{view}.npy", "a view's true first-surface depth", read=read_npy, optional=True),
    view_depth_opaque=Artifact("gt/depth_opaque/{view}.npy", "a view's true depth of the first opaque surface",
                               read=read_npy, optional=True),
    sensor=Artifact("sensor/depth.npy", "the structured-light sensor's depth (float32 metres, NaN holes)",
                    read=read_npy, when=_sensor, camera="sensor_camera"),
    truth=Artifact("sensor/gt_depth.npy", "the true first surface's depth in the sensor's view", read=read_npy,
                   when=_sensor, camera="sensor_camera"),
    truth_opaque=Artifact("sensor/gt_depth_opaque.npy", "the true depth of the first opaque surface in the "
                          "sensor's view", read=read_npy, when=_sensor, camera="sensor_camera"),
    sensor_camera=Artifact("sensor/camera.json", "the sensor's camera", read=read_json, when=_sensor),
    sensor_image=Artifact("sensor/image.png", "the sensor camera's colour image", when=_sensor),
    sensor_mask=Artifact("sensor/mask.png", "the objects' ids in the sensor's view (0: table)", when=_sensor),
    contact_sheet=Artifact("contact_sheet.png", "some views, the sensor's image and depths side by side"),
    metrics=Artifact("metrics.json", "views, sizes and the sensor's holes on the objects", read=read_json),
)


def run(ctx, p: Params) -> None:
    import cv2

    if p.object:
        from pipeline.scenes.objects import LIBRARY

        if p.object not in LIBRARY:
            raise UserError(f"scene: object {p.object!r} is not in the library ({', '.join(sorted(LIBRARY))})")
        p = replace(p, objects=[ObjectSpec(p.object)])
    from pipeline.cameras import Camera, intrinsics_from_fov, look_at, phoxi_s
    from pipeline.formats.transforms import write_transforms
    from pipeline.scenes import board as B, lights as L, rigs
    from pipeline.scenes.contact_sheet import colorize_depth, contact_sheet
    from pipeline.scenes.renderer import SceneRenderer, SensorModel, srgb8, view_seed

    _check(p)
    rng = ctx.rng() if p.layout_seed is None else np.random.default_rng([ctx.seed, p.layout_seed])
    objects = _build_objects(ctx, p, rng)
    board = B.make_board(half=p.board_half, marker=p.board_marker)
    panels = (L.single(p.light_height, radiance=p.light_radiance) if p.lights == "single"
              else L.array(p.light_grid, p.light_height, radiance=p.light_radiance))
    renderer = SceneRenderer(objects, board, panels, table_half=p.table_half, env_scale=p.environment,
                             device="cpu" if ctx.device == "cpu" else ctx.device)
    cameras = _cameras(p.cameras, Camera, intrinsics_from_fov, rigs)
    test = [i for i in range(len(cameras)) if p.cameras.test_every and i % p.cameras.test_every == 0]

    out = ctx.out
    for sub in ("images", "gt/depth", "gt/depth_opaque", "gt/mask", "gt/meshes", "sensor"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    _write_scene(ctx, objects, panels, board, p)

    started = time.perf_counter()
    thumbs = []

    def render(i: int) -> np.ndarray:
        return renderer.render(cameras[i], p.test_spp if i in test else p.spp, p.max_bounces,
                               light_samples=p.light_samples, seed=view_seed(ctx.seed, i))

    # Warp's CPU kernels run on one core and release the GIL: one thread per core renders
    # views side by side (bit-identical to rendering them in turn).
    workers = 1 if renderer.device != "cpu" else max(1, min(os.cpu_count() or 1, 8))
    with ThreadPoolExecutor(workers) as pool:
        for i, linear in ctx.track(zip(range(len(cameras)), pool.map(render, range(len(cameras)))),
                                   "rendering views", total=len(cameras)):
            _write_view(ctx, i, cameras[i], srgb8(linear, p.exposure), renderer, i in test, thumbs)
    render_seconds = time.perf_counter() - started


    train = [i for i in range(len(cameras)) if i not in test]
    files = [f"images/{i:04d}.png" for i in range(len(cameras))]
    aabb = _scene_aabb(objects, p.table_half)
    extra = {"aabb": aabb, "world": "z up, metres, table top at z = 0", "aabb_scale": 1}
    write_transforms(OUTPUTS.path(out, "views"), [cameras[i] for i in train], [files[i] for i in train], extra)
    write_transforms(OUTPUTS.path(out, "train_views"), [cameras[i] for i in train], [files[i] for i in train], extra)
    write_transforms(OUTPUTS.path(out, "test_views"), [cameras[i] for i in test], [files[i] for i in test], extra)
    write_transforms(OUTPUTS.path(out, "true_cameras"), cameras, [f"../{f}" for f in files], extra,
                     [{"split": "test" if i in test else "train"} for i in range(len(cameras))])

    sheet = list(thumbs)
    if p.sensor.enabled:
        s = p.sensor
        cam = phoxi_s().with_pose(look_at(s.eye, s.target))
        model = SensorModel(projector_baseline=s.projector_baseline, grazing_deg=s.grazing_deg,
                            highlight_radiance=s.highlight_radiance, noise_sigma=s.noise_sigma)
        depth = renderer.sensor(cam, model, seed=view_seed(ctx.seed, 10**6))
        first, opaque, ids = renderer.ground_truth(cam)
        rgb = srgb8(renderer.render(cam, p.spp, p.max_bounces, light_samples=p.light_samples,
                                    seed=view_seed(ctx.seed, 10**6 + 1)), p.exposure)
        np.save(OUTPUTS.path(out, "sensor"), depth)
        np.save(OUTPUTS.path(out, "truth"), first)
        np.save(OUTPUTS.path(out, "truth_opaque"), opaque)
        cv2.imwrite(str(OUTPUTS.path(out, "sensor_mask")), ids.astype(np.uint8))
        cv2.imwrite(str(OUTPUTS.path(out, "sensor_image")), rgb[..., ::-1])
        OUTPUTS.path(out, "sensor_camera").write_text(json.dumps(cam.to_json(), indent=1))
        ctx.log.camera("world/sensor", cam, image=rgb, depth=depth, static=True)
        lo, hi = float(np.nanmin(first)), float(np.nanmax(first))
        sheet += [(rgb, "sensor camera"), (colorize_depth(first, lo, hi), "true depth (first surface)"),
                  (colorize_depth(depth, lo, hi), "structured-light depth (black: none)")]
        sensor_holes = float(np.isnan(depth[ids > 0]).mean()) if (ids > 0).any() else 0.0
    else:
        sensor_holes = None
    cv2.imwrite(str(OUTPUTS.path(out, "contact_sheet")), contact_sheet([a for a, _ in sheet], [b for _, b in sheet])[..., ::-1])
    ctx.timings["render views"] = render_seconds
    ctx.timings["per view"] = render_seconds / max(len(cameras), 1)
    ctx.write_metrics({"views": len(cameras), "train_views": len(train), "test_views": len(test),
                       "width": p.cameras.width, "height": p.cameras.height, "spp": p.spp, "test_spp": p.test_spp,
                       "device": renderer.device, "objects": [o.name for o in objects],
                       "sensor_hole_fraction_on_objects": sensor_holes})


def _write_view(ctx, i: int, cam, rgb: np.ndarray, renderer, is_test: bool, thumbs: list) -> None:
    import cv2

    out = ctx.out
    first, opaque, ids = renderer.ground_truth(cam)
    cv2.imwrite(str(out / "images" / f"{i:04d}.png"), rgb[..., ::-1])
    np.save(OUTPUTS.path(out, "view_depth", view=f"{i:04d}"), first)
    np.save(OUTPUTS.path(out, "view_depth_opaque", view=f"{i:04d}"), opaque)
    cv2.imwrite(str(out / "gt" / "mask" / f"{i:04d}.png"), ids.astype(np.uint8))
    ctx.log.set_time("view", i)
    ctx.log.camera(f"world/cameras/{i:04d}", cam, image=rgb, depth=first)
    if len(thumbs) < 12:
        thumbs.append((rgb, f"view {i}" + (" (test)" if is_test else "")))


def _check(p: Params) -> None:
    from pipeline.scenes.objects import LIBRARY

    if not p.objects:
        raise UserError("scene: objects is empty; list at least one object")
    for i, o in enumerate(p.objects):
        if o.shape == "file" and o.file is None:
            raise UserError(f"scene: objects[{i}] has shape = \"file\" but no file")
        if o.shape != "file" and o.shape not in LIBRARY:
            raise UserError(f"scene: objects[{i}].shape {o.shape!r} is not in the library "
                            f"({', '.join(sorted(LIBRARY))}) nor \"file\"")
        if len(o.color) != 3:
            raise UserError(f"scene: objects[{i}].color needs 3 values")
    if p.spp < 1 or p.test_spp < 1 or p.max_bounces < 1:
        raise UserError("scene: spp, test_spp and max_bounces must be at least 1")
    c = p.cameras
    if c.width < 8 or c.height < 8:
        raise UserError("scene: cameras.width and cameras.height must be at least 8")


def _build_objects(ctx, p: Params, rng):
    """The objects at rest on the table; each one's convex decomposition (the execute stage's
    collision shapes, also those of the drop) is written to gt/collision/."""
    from pipeline.scenes import objects as O, placement
    from pipeline.scenes.renderer import PlacedObject
    from pipeline.sim.hulls import write_convex_hulls

    hull_dir = ctx.out / "gt" / "collision"

    meshes, materials, names = [], [], []
    for i, spec in enumerate(p.objects):
        if spec.shape == "file":
            try:
                mesh = O.load_file(spec.file, spec.scale)
            except Exception as e:  # trimesh raises many kinds
                raise UserError(f"scene: objects[{i}].file {spec.file}: cannot load a mesh ({e})") from None
            default = O.GLASS
            name = spec.file.stem
        else:
            mesh = O.build(spec.shape)
            default = O.LIBRARY[spec.shape][1]
            name = spec.shape
        material = {"default": default, "glass": O.GLASS, "plastic": O.PLASTIC}.get(spec.material) or \
            O.diffuse(spec.color, spec.checker)
        meshes.append(mesh)
        materials.append(material)
        names.append(f"{i:02d}_{name}")
    masses = [spec.mass or float(abs(m.volume)) * mat.density for spec, m, mat in zip(p.objects, meshes, materials)]
    hull_files = [hull_dir / f"{n}.obj" for n in names]
    for mesh, f in ctx.track(list(zip(meshes, hull_files)), "convex decomposition", total=len(meshes)):
        write_convex_hulls(f, mesh)
    poses = placement.drop(meshes, masses, rng, p.layout, [s.upright for s in p.objects],
                           frictions=[m.friction for m in materials], collision_files=hull_files)
    return [PlacedObject(n, m, pose, mat, mass) for n, m, pose, mat, mass in zip(names, meshes, poses, materials, masses)]


def _cameras(c: CameraRig, Camera, intrinsics_from_fov, rigs):
    fx, fy, cx, cy = intrinsics_from_fov(c.width, c.height, c.fov)
    if c.fx:
        fx, fy = c.fx, (c.fy or c.fx)
    cx, cy = (c.cx or cx), (c.cy or cy)
    try:
        if c.rig == "hemisphere":
            poses = rigs.hemisphere(c.radius, c.elevations, c.per_ring, c.target)
        elif c.rig == "grid":
            poses = rigs.workcell_grid(c.grid_n, c.grid_size, c.grid_height)
        else:
            poses = rigs.explicit(c.poses)
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"scene: cameras: {e}") from None
    if not poses:
        raise UserError("scene: the camera rig has no cameras")
    return [Camera(c.width, c.height, fx, fy, cx, cy, pose) for pose in poses]


def _render_record(p: Params) -> dict:
    """What renders this scene again from its record (pipeline/scenes/recorded.py), the lights,
    objects and cameras aside."""
    s = p.sensor
    return {"spp": p.spp, "test_spp": p.test_spp, "max_bounces": p.max_bounces, "light_samples": p.light_samples,
            "exposure": p.exposure, "environment": p.environment, "table_half": p.table_half,
            "board": {"half": p.board_half, "marker": p.board_marker},
            "sensor": {"enabled": s.enabled, "eye": list(s.eye), "target": list(s.target),
                       "projector_baseline": s.projector_baseline, "grazing_deg": s.grazing_deg,
                       "highlight_radiance": s.highlight_radiance, "noise_sigma": s.noise_sigma}}


def _scene_aabb(objects, table_half: float) -> list[list[float]]:
    """The box a NeRF samples in: the whole table top, from just below it to above the objects."""
    top = max(float(o.world_mesh().bounds[1][2]) for o in objects) + 0.03
    return [[-table_half, -table_half, -0.01], [table_half, table_half, top]]


def _write_scene(ctx, objects, panels, board, p: Params) -> None:
    """gt/scene.json (with the settings that render the scene again: pipeline/scenes/recorded.py)
    and each object's mesh (its convex pieces are in gt/collision/ already)."""
    from pipeline.scenes.placement import TABLE_FRICTION

    out = ctx.out / "gt"
    records = []
    for k, o in enumerate(objects):
        mesh_file, hull_file = f"meshes/{o.name}.obj", f"collision/{o.name}.obj"
        o.mesh.export(out / mesh_file)
        records.append({"id": k + 1, "name": o.name, "mesh": mesh_file, "collision": hull_file, "pose": o.pose.tolist(),
                        "mass": o.mass, "friction": o.material.friction,
                        "material": {"kind": o.material.kind, "ior": o.material.ior, "color": list(o.material.color),
                                     "checker": o.material.checker}})
        wm = o.world_mesh()
        glass = o.material.kind == "dielectric"
        color = (170, 210, 255, 90) if glass else tuple(int(255 * c) for c in o.material.color) + (255,)
        ctx.log.mesh(f"world/objects/{o.name}", wm.vertices, wm.faces, color)
    doc = {"objects": records, "mask_ids": "0 = table and background, id = objects[k].id",
           "table": {"plane": "z = 0", "board": "board.json", "friction": TABLE_FRICTION},
           "layout": p.layout, "render": _render_record(p),
           "lights": [{"center": l.center.tolist(), "u": l.u.tolist(), "v": l.v.tolist(),
                       "radiance": l.radiance.tolist()} for l in panels]}
    (out / "scene.json").write_text(json.dumps(doc, indent=1))
    (out / "board.json").write_text(json.dumps(board.to_json(), indent=1))
