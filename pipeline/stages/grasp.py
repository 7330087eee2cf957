"""Parallel-jaw grasps planned on a depth image, Dex-Net style: antipodal candidates sampled on
the image, scored by robust analytic metrics, collision-checked in Warp (the YuMi gripper swept
along its approach against the depth's point cloud and the table).

Reads a depth image (float32 metres, z-depth, NaN for holes) and its camera from the input
stage, named as the input's kind declares it: `depth = "threshold"` (or vanilla, median) of a
depth stage, `"truth"` (the true first surface) or `"sensor"` (the structured-light sensor) of
a scene stage or of a depth stage rendered from the scene's sensor; from a kind that declares
no depth images, a file in its folder with its `camera`. Writes grasps.json (ranked:
collision-free first, then quality), metrics.json and grasps.png (the depth with the best grasps
drawn as jaws: green to red by quality, the best one thick).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np

from pipeline.engine.artifacts import Artifact, Outputs, read_json
from pipeline.engine.errors import UserError
from pipeline.engine.params import NonNegativeInt, ParamError
from pipeline.grasp.policy import PlanConfig


@dataclass
class Params(PlanConfig):
    """The planning settings (speckle_px, policy, candidates, cem, sampler, quality, collision:
    pipeline/grasp/policy.py), then which depth image to plan on and what to draw."""

    depth: str = "truth"
    """The depth image: the name of one the input's kind declares (threshold, vanilla, median,
    sensor, truth), or a file in the input's folder ((h, w) float32 z-depth in metres, NaN holes)
    when its kind declares none."""
    camera: str = ""
    """Its camera (transforms.json-style intrinsics and camera-to-world): unset, the one the input
    declares with the depth image; else a file in the input's folder."""
    mask: str = ""
    """Optional segmentation image in the input's folder, or an absolute path (nonzero = an
    object); grasps then start on its edges only."""
    log_top: NonNegativeInt = 10
    """Grasps drawn in Rerun (the best ones, as gripper boxes coloured by quality)."""
    log_rejected: bool = False
    """Also draw the colliding candidates in Rerun."""

    def check_params(self) -> None:
        if not self.depth:
            raise ParamError("depth", "expected a depth image the input declares, or a file in its folder, "
                                      "got an empty string")


OUTPUTS = Outputs(
    grasps=Artifact("grasps.json", "the grasps ranked (collision-free first, then quality), with the depth's camera",
                    read=read_json),
    picture=Artifact("grasps.png", "the depth with the best grasps drawn as jaws"),
    metrics=Artifact("metrics.json", "candidates, collision-free ones and the best grasp's metrics", read=read_json),
)


def check_inputs(p: Params, upstream) -> None:
    """`depth` names a depth image the input's kind declares (any file, for a kind that declares none)."""
    from pipeline.engine.artifacts import outputs_of

    if not upstream:
        return
    declared = outputs_of(upstream[0].module.__name__).depth_images()
    if declared and p.depth not in declared:
        raise ParamError("depth", f"expected one of the depth images {upstream[0].name} ({upstream[0].kind}) "
                                  f"declares: {', '.join(declared)}; got {p.depth!r}")


def run(ctx, p: Params) -> None:
    import cv2

    from pipeline.cameras import Camera
    from pipeline.grasp.planner import plan_grasps

    if not ctx.input_names:
        raise UserError("grasp: needs an input stage holding a depth image (the scene or depth stage)")
    source = ctx.upstream()[0]
    stage, folder = source.name, source.folder
    depth_file, depth_rel, camera_file, camera_rel = _depth_and_camera(source, p)
    # Messages name the files as the input stage holds them, not by its store folder.
    shown = {"depth": f"{depth_rel} (from stage {stage})", "camera": f"{camera_rel} (from stage {stage})"}
    try:
        depth = np.load(depth_file)
    except (ValueError, OSError, EOFError) as e:
        raise UserError(f"grasp: depth {shown['depth']} is not a .npy array ({e.__class__.__name__}: {e})") from None
    if not isinstance(depth, np.ndarray):  # np.load opens a .npz archive as well
        raise UserError(f"grasp: depth {shown['depth']} is a .npz archive, not a .npy array")
    try:
        camera = Camera.from_json(json.loads(camera_file.read_text()))
    except (ValueError, KeyError, TypeError, OverflowError) as e:
        raise UserError(f"grasp: camera {shown['camera']} is not a camera file ({e.__class__.__name__}: {e})") from None
    from pipeline.formats.transforms import camera_problem

    problem = camera_problem(camera)
    if problem:
        raise UserError(f"grasp: camera {shown['camera']}: {problem}")
    depth = _checked_depth(depth, shown["depth"], camera, shown["camera"])
    mask = None
    if p.mask:
        m = cv2.imread(str(folder / p.mask), cv2.IMREAD_UNCHANGED)
        if m is None or m.shape[:2] != depth.shape:
            raise UserError(f"grasp: mask {p.mask!r} is missing or not {camera.width} x {camera.height}")
        mask = (m if m.ndim == 2 else m[..., 0]) > 0

    from pipeline.grasp.policy import plan

    device = "cpu" if ctx.device in ("cpu", "auto") else ctx.device
    t = time.perf_counter()
    try:
        planned, depth, speckles = plan(depth, camera, p, ctx.rng(), mask, device)
    except ValueError as e:
        raise UserError(f"grasp: depth {shown['depth']}: {e}") from None
    seconds = time.perf_counter() - t
    grasps = planned.to_json()
    OUTPUTS.path(ctx.out, "grasps").write_text(json.dumps({"camera": camera.to_json(), "depth": depth_rel,
                                                           "grasps": grasps}, indent=1))
    cv2.imwrite(str(OUTPUTS.path(ctx.out, "picture")), _picture(depth, planned, camera, p)[..., ::-1])
    free = [g for g in grasps if g["collision_free"]]
    best = grasps[0] if grasps else None
    # The planning time goes to the manifest, not the artifact: the same grasps give the same
    # bytes, so a rerun upstream that changes nothing does not rerun the trials.
    ctx.timings["planning"] = seconds
    ctx.write_metrics({
        "depth": p.depth, "policy": p.policy, "candidates": len(grasps), "collision_free": len(free),
        "with_contacts": int(planned.found.sum()), "speckle_pixels_removed": speckles,
        "best_quality": best["quality"] if best else None,
        "best_collision_free": best["collision_free"] if best else None,
        "best_robust_ferrari_canny": best["metrics"]["robust_ferrari_canny"] if best else None,
        "best_gravity_resistance": best["metrics"]["gravity_resistance"] if best else None,
    })
    if ctx.log.enabled:
        ctx.log.camera("world/camera", camera, depth=depth, static=True)
        ctx.log.points("world/points", planned.points, radii=0.001)  # the cloud the grasps were checked against
        _log_grasps(ctx, planned, p)


def _depth_and_camera(source, p: Params) -> tuple:
    """(depth file, its name in the input, camera file, its name) of the grasp input `source`:
    the depth image its kind declares by the name `depth`, with the camera declared with it;
    else the files of those names in its folder."""
    declared = source.outputs.depth_images()
    if p.depth in declared:
        camera = p.camera or source.outputs[p.depth].camera
        depth_rel = source.relative(p.depth)
        camera_rel = source.relative(camera) if camera in source.outputs else camera
    elif declared:
        raise UserError(f"grasp: depth = {p.depth!r}: input {source.name} (kind {source.kind}) declares the depth "
                        f"images {', '.join(declared)}")
    else:
        if not p.camera:
            raise UserError(f"grasp: input {source.name} (kind {source.kind}) declares no depth images, so `depth` is "
                            f"a file in its folder and `camera` must name its camera file too")
        depth_rel, camera_rel = p.depth, p.camera
    files = []
    for rel, what in ((depth_rel, "depth"), (camera_rel, "camera")):
        f = source.folder / rel
        if not f.is_file():
            raise UserError(f"grasp: {what} file {rel} not found in stage {source.name}'s folder "
                            f"(parameter `{what}` = {getattr(p, what) or rel!r})")
        files.append(f)
    return files[0], depth_rel, files[1], camera_rel


def _checked_depth(depth: np.ndarray, shown: str, camera, camera_shown: str) -> np.ndarray:
    """The depth image, checked: a 2-D float array of its camera's size, every pixel NaN (a hole),
    0 (a hole too, as depth cameras write them) or a positive finite z-depth, at least one of them
    valid. Returned as a float copy with NaN for every hole; bad input is a one-line UserError
    naming the file as `shown`."""
    if depth.ndim != 2:
        raise UserError(f"grasp: depth {shown} is a {depth.ndim}-D array of shape {list(depth.shape)}; expected a "
                        "2-D (h, w) image of metres")
    if depth.dtype.kind != "f":
        raise UserError(f"grasp: depth {shown} holds {depth.dtype} values; expected float metres")
    if depth.shape != (camera.height, camera.width):
        raise UserError(f"grasp: depth {shown} is {depth.shape[1]} x {depth.shape[0]} (shape {list(depth.shape)}), "
                        f"but its camera {camera_shown} is {camera.width} x {camera.height}")
    depth = depth.astype(depth.dtype if depth.dtype in (np.float32, np.float64) else np.float32)
    infinite = int(np.isinf(depth).sum())
    if infinite:
        raise UserError(f"grasp: depth {shown}: {infinite} of {depth.size} pixels are infinite; expected metres, "
                        "NaN (or 0) where there is no depth")
    negative = depth < 0
    if negative.any():
        raise UserError(f"grasp: depth {shown}: {int(negative.sum())} of {depth.size} pixels are negative (down to "
                        f"{float(depth[negative].min()):.3g}); expected z-depth in metres in front of the camera, "
                        "NaN (or 0) where there is no depth")
    depth[depth == 0] = np.nan
    if not np.isfinite(depth).any():
        raise UserError(f"grasp: depth {shown} holds no valid depth (every pixel NaN or 0)")
    return depth


def _picture(depth: np.ndarray, planned, camera, p: Params) -> np.ndarray:
    """(h, w, 3) uint8 RGB: the depth in false colour with the best collision-free grasps as
    jaw lines at their full opening."""
    from pipeline.grasp.jaw_lines import draw_jaws
    from pipeline.scenes.contact_sheet import colorize_depth

    rgb = np.ascontiguousarray(colorize_depth(depth))
    best = [k for k in range(len(planned)) if not planned.colliding[k]][:p.log_top]
    for rank, k in reversed(list(enumerate(best))):
        u, v = planned.image.centre[k]
        half = p.sampler.gripper_width / 2 * camera.fx / planned.image.depth[k]
        q = float(np.clip(planned.robust_force_closure[k], 0, 1))
        color = (int(255 * (1 - q)), int(255 * q), 0) if rank else (255, 255, 255)
        draw_jaws(rgb, u, v, planned.image.angle[k], half, color, 3 if rank == 0 else 1)
    return rgb


def _log_grasps(ctx, planned, p: Params) -> None:
    from scipy.spatial.transform import Rotation

    from pipeline.grasp.collision import grasp_frames, gripper_boxes

    n = len(planned)
    show = list(range(min(p.log_top, n)))
    if p.log_rejected:
        show += [k for k in range(n) if planned.colliding[k] and k not in show]
    for name, idx in (("grasps/best", [k for k in show if not planned.colliding[k]]),
                      ("grasps/rejected", [k for k in show if planned.colliding[k]])):
        if not idx:
            continue
        idx = np.array(idx)
        x, y, z = grasp_frames(planned.closing[idx], planned.approach[idx])
        rot = Rotation.from_matrix(np.stack([x, y, z], 2)).as_quat()  # (k, 4) xyzw
        boxes, halves = gripper_boxes(planned.centre[idx], planned.closing[idx], planned.approach[idx],
                                      p.sampler.gripper_width, p.collision.geometry)
        q = np.clip(planned.robust_force_closure[idx], 0, 1)
        colors = np.where(planned.colliding[idx][:, None], [[220, 60, 60, 255]],
                          np.stack([255 * (1 - q), 200 * q, np.full_like(q, 60), np.full_like(q, 255)], 1))
        k = len(idx)
        ctx.log.boxes(name, boxes.reshape(-1, 3), np.tile(halves, (k, 1)), np.repeat(rot, 3, 0),
                      np.repeat(colors.astype(np.uint8), 3, 0), static=True)
