"""The calibrate stage's three ways to poses: markers + bundle adjustment, validated given
poses, and a COLMAP model aligned to the board."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.calibration.board_search import pose_from_board, projected_markers, single_marker_poses
from pipeline.calibration.bundle import Intrinsics, adjust, initial_pose
from pipeline.calibration.markers import (BoardSpec, Detection, aruco_dictionary, detect, make_detector,
                                         srgb_to_linear)
from pipeline.calibration.rigid import similarity
from pipeline.cameras import rigid_problem
from pipeline.calibration.views import View, resolve_image
from pipeline.cameras import OPENGL_TO_OPENCV, Camera
from pipeline.engine.errors import UserError


@dataclass
class Result:
    method: str
    views: list[View]
    """Every view; `camera` is None for those rejected (the report says why)."""
    report: dict
    metrics: dict = field(default_factory=dict)
    undistorted: dict[int, np.ndarray] | None = None
    """Index among the usable views -> undistorted BGR image, when distortion was removed."""
    guesses: dict[int, list[Camera]] = field(default_factory=dict)
    """Index of a rejected view -> first guesses of its camera, best first (image features too
    few to trust, one marker's planar-PnP solutions): the train stage can place such a view by
    fitting a guess to its trained field."""


def _read(path: Path) -> tuple[np.ndarray | None, str | None]:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return None, "unreadable image" if path.exists() else "image file missing"
    return img, None


def rejected_files(records: list[dict], limit: int = 3) -> str:
    """The rejected views of a report, for a one-line message: the first few files with their
    reasons and the count, the folder named once when they share one:
    'in /photos: 0000.png (unreadable image), 0001.png (0 board marker(s) found, min_markers = 2), ... (48 files rejected)'."""
    bad = [r for r in records if r.get("reason")]
    if not bad:
        return f"{len(records)} view(s) given, none rejected"
    paths = [Path(r["file"]) for r in bad]
    folders = {f.parent for f in paths}
    folder = folders.pop() if len(folders) == 1 and paths[0].parent != Path(".") else None
    names = [f.name if folder else str(f) for f in paths]
    listed = ", ".join(f"{n} ({r['reason']})" for n, r in zip(names[:limit], bad))
    return ((f"in {folder}: " if folder else "") + listed
            + (f", ... ({len(bad)} files rejected)" if len(bad) > limit else ""))


def _expected_size(views: list[View], images: list[np.ndarray | None]) -> tuple[int, int] | None:
    nominal = [(v.camera.width, v.camera.height) for v in views if v.camera is not None]
    sizes = nominal or [(im.shape[1], im.shape[0]) for im in images if im is not None]
    return Counter(sizes).most_common(1)[0][0] if sizes else None


START_VIEWS = 4
"""Views placed by their markers that aruco_features needs for its first adjustment."""
GUESS_INLIERS = 12
"""Image features that must agree on a pose for it to be handed on as a rejected view's first
guess (RANSAC PnP's pose from fewer is seldom near the truth)."""
MAX_GUESSES = 3
"""First guesses handed on for a rejected view, at most."""


def calibrate_with_markers(ctx, views: list[View], board_file: Path, p) -> Result:
    try:
        board = BoardSpec.load(board_file)
    except (OSError, ValueError, KeyError) as e:
        raise UserError(f"calibrate: board {board_file}: {e}") from None
    detector = make_detector(board.dictionary)
    reads = [_read(v.path) for v in views]
    images = [img for img, _ in reads]
    size = _expected_size(views, images)
    records = [{"file": str(v.path), "split": v.split} for v in views]
    detections: dict[int, Detection] = {}
    decoded: dict[int, Detection] = {}
    """Every readable view's decoded markers, enough or not (the board search starts from them)."""
    for i, (v, img) in enumerate(zip(views, images)):
        if img is None:
            records[i]["reason"] = reads[i][1]
        elif (img.shape[1], img.shape[0]) != size:
            records[i]["reason"] = f"image is {img.shape[1]}x{img.shape[0]}, the others {size[0]}x{size[1]}"
        else:
            det = detect(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), board, detector)
            records[i].update(markers=det.n_markers, corners=len(det.image_points))
            decoded[i] = det
            if det.n_markers < p.min_markers:
                records[i]["reason"] = f"{det.n_markers} board marker(s) found, min_markers = {p.min_markers}"
            else:
                detections[i] = det
    if size is None:
        raise UserError(f"calibrate: none of the images could be read: {rejected_files(records)}")
    intr0 = _initial_intrinsics(views, size, p)
    poses0 = {}
    for i, det in detections.items():
        pose = initial_pose(det, intr0)
        if pose is None:
            records[i]["reason"] = "PnP found no pose"
        else:
            poses0[i] = pose
    # aruco_features places more views after the first adjustment (board search, features), so
    # it needs only enough to start from; the stage counts every placed view against min_views.
    start = min(p.min_views, START_VIEWS) if p.method == "aruco_features" else p.min_views
    if len(poses0) < max(start, 1):
        need = f"the {start} aruco_features starts from" if start < p.min_views else f"min_views = {p.min_views}"
        raise UserError(f"calibrate: {len(poses0)} view(s) with enough markers, fewer than {need}: "
                        f"{rejected_files(records)}")
    refine = ((("fx", "fy") if p.refine_focal else ()) + (("cx", "cy") if p.refine_principal_point else ())
              + (("k1", "k2") if p.distortion else ()))
    ba, used = _adjusted(sorted(poses0), detections, poses0, intr0, refine, records, p)
    initial = dict(poses0)
    """Each view's first pose, for the recording."""
    search = p.method == "aruco_features"
    if search:
        # Each placed view's markers that the decoder missed, found from its adjusted pose
        # (board_search), join its decoded ones; then all are adjusted again.
        for k, i in enumerate(used):
            detections[i] = _with_projected_markers(images[i], detections[i], board, ba.intrinsics, ba.poses[k])
            poses0[i] = ba.poses[k]
        ba, used = _adjusted(used, detections, poses0, ba.intrinsics, refine, records, p)
    # Views left out so far get a second look: the board's markers searched for from a first
    # pose that one decoded marker gives (board_search), with the intrinsics adjusted so far.
    rescued = []
    for i in sorted(set(decoded) - set(used)) if search else ():
        if decoded[i].n_markers == 0:
            continue
        hit = pose_from_board(cv2.cvtColor(images[i], cv2.COLOR_BGR2GRAY), decoded[i], board, ba.intrinsics,
                              p.min_markers)
        if hit is None:
            records[i]["reason"] += "; the board search found no pose either"
            continue
        poses0[i], detections[i] = hit
        initial[i] = hit[0]
        records[i].pop("reason")
        records[i].update(board_search_markers=hit[1].n_markers)
        rescued.append(i)
    if rescued:
        # Again from where the first adjustment ended, so that it only has the new views to fit.
        poses0.update({i: ba.poses[k] for k, i in enumerate(used)})
        ba, used = _adjusted(sorted(used + rescued), detections, poses0, ba.intrinsics, refine, records, p)

    w, h = size
    k_cv = ba.intrinsics.K
    out_views = [View(v.path, v.split, None) for v in views]
    for k, i in enumerate(used):
        cam = Camera.from_opencv(w, h, k_cv, ba.poses[k])
        out_views[i].camera = cam
        records[i].update(status="used", rms_px=ba.rms(k), inliers=int(ba.inliers[k].sum()),
                          markers_used=detections[i].n_markers)
        init = Camera.from_opencv(w, h, intr0.K, initial[i])
        ctx.log.camera(f"world/initial/{i:04d}", init, static=True)
        ctx.log.camera(f"world/refined/{i:04d}", cam, image=images[i][..., ::-1], static=True)
        det = detections[i]
        # Rerun draws pixel centres at +0.5, like our convention; OpenCV's are at integers.
        ctx.log.points2d(f"world/refined/{i:04d}/image/detected", det.image_points + 0.5, colors=[0, 220, 0], radii=1.5)
        ctx.log.points2d(f"world/refined/{i:04d}/image/reprojected", det.image_points + ba.residuals[k] + 0.5,
                         colors=[230, 30, 30], radii=1.0)
        ctx.log.set_time("view", i)
        ctx.log.scalar("reprojection_rms_px", ba.rms(k))
    guesses = {}
    if search:
        guesses = _register_by_features(ctx, out_views, images, decoded, used, ba, records, p)
    for r in records:
        if "status" not in r:
            r["status"] = "rejected"
    undistorted = None
    if p.distortion:
        undistorted = {}
        usable = [i for i, v in enumerate(out_views) if v.camera is not None]
        for k, i in enumerate(usable):
            undistorted[k] = cv2.undistort(images[i], k_cv, ba.intrinsics.dist)
    report = {"method": p.method, "board": str(board_file), "intrinsics_initial_opencv": intr0.as_dict(),
              "intrinsics_refined_opencv": ba.intrinsics.as_dict(), "refined": list(refine),
              "overall_rms_px": ba.overall_rms(), "views": records}
    metrics = {"overall_rms_px": ba.overall_rms(), "fx": ba.intrinsics.fx, "fy": ba.intrinsics.fy,
               "cx": ba.intrinsics.cx + 0.5, "cy": ba.intrinsics.cy + 0.5,
               "k1": ba.intrinsics.k1, "k2": ba.intrinsics.k2}
    return Result(p.method, out_views, report, metrics, undistorted, guesses)


def _with_projected_markers(image: np.ndarray, det: Detection, board: BoardSpec, intr: Intrinsics,
                            w2c: np.ndarray) -> Detection:
    """`det` with the board's markers that the pose `w2c` puts wholly in view and that
    board_search finds there, those it does not hold already."""
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    dictionary = aruco_dictionary(board.dictionary)
    found = projected_markers(gray, srgb_to_linear(gray), board, dictionary, intr, w2c)
    new = ~np.isin(found.marker_ids, det.marker_ids)
    if not new.any():
        return det
    return Detection(np.concatenate([det.image_points, found.image_points[new]]),
                     np.concatenate([det.world_points, found.world_points[new]]),
                     np.concatenate([det.marker_ids, found.marker_ids[new]]))


def _register_by_features(ctx, out_views: list[View], images, decoded: dict[int, Detection], used: list[int], ba,
                          records: list[dict], p) -> dict[int, list[Camera]]:
    """Views still without a pose, registered by their image features against the views placed
    so far (feature_registration), each guided by its decoded markers' planar-PnP solutions
    where it has any; a view placed so joins the known ones, and those left are tried again
    while any is placed. Their cameras go into out_views; their records say how. Returns the
    first guesses of the views left (Result.guesses; none with `distortion`): the pose on which
    fewer than min_feature_inliers but at least GUESS_INLIERS features agree, then the
    planar-PnP solutions of their decoded markers."""
    from pipeline.calibration import feature_registration as fr

    left = [i for i in sorted(decoded) if i not in used]
    if not left:
        return {}
    intr = ba.intrinsics

    def gray(i):
        img = cv2.undistort(images[i], intr.K, intr.dist) if p.distortion else images[i]
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)

    pinhole = Intrinsics(intr.fx, intr.fy, intr.cx, intr.cy)  # the features are undistorted
    known = {i: (fr.features(gray(i)), ba.poses[k]) for k, i in enumerate(used)}
    h, w = images[used[0]].shape[:2]
    features = {i: fr.features(gray(i)) for i in left}
    guesses = {i: single_marker_poses(decoded[i], intr) for i in left}
    with ctx.progress(len(left), "registering views by image features") as bar:
        while left:
            placed = []
            for i in left:
                found = fr.register(features[i], known, pinhole, guesses[i], p.min_feature_inliers)
                if found is None:
                    continue
                placed.append(i)
                known[i] = (features[i], found.w2c)
                out_views[i].camera = Camera.from_opencv(w, h, intr.K, found.w2c)
                records[i].pop("reason")
                records[i].update(status="used", registered_by="features", feature_inliers=found.inliers,
                                  feature_matches=found.matches, rms_px=found.rms_px)
                ctx.log.camera(f"world/refined/{i:04d}", out_views[i].camera, image=images[i][..., ::-1], static=True)
                bar.advance()
            left = [i for i in left if i not in placed]
            if not placed:
                break
    out = {}
    for i in left:
        records[i]["reason"] += f"; fewer than min_feature_inliers = {p.min_feature_inliers} image features agree on a pose"
        if p.distortion:
            continue  # no guesses: their images would need undistorting as the placed views' are
        weak = fr.register(features[i], known, pinhole, guesses[i], min(GUESS_INLIERS, p.min_feature_inliers))
        poses = ([weak.w2c] if weak is not None else []) + guesses[i]
        if poses:
            out[i] = [Camera.from_opencv(w, h, intr.K, w2c) for w2c in poses[:MAX_GUESSES]]
            records[i]["guesses"] = len(out[i])
            if weak is not None:
                records[i]["guess_feature_inliers"] = weak.inliers
    return out


def _adjusted(used: list[int], detections: dict[int, Detection], poses0: dict[int, np.ndarray], intr0: Intrinsics,
              refine: tuple[str, ...], records: list[dict], p):
    """Bundle adjustment of the views `used`, again without those whose markers disagree with
    the solution or whose reprojection RMS is too large (their records say why), for as long as
    min_views remain. Returns (the adjustment, the views it holds)."""
    while True:
        ba = adjust([detections[i] for i in used], [poses0[i] for i in used], intr0, refine,
                    outlier_px=p.outlier_px)
        bad = {}
        for k, i in enumerate(used):
            kept = int(ba.inliers[k].sum()) // 4
            if kept < p.min_markers:
                bad[i] = (f"{kept} of {detections[i].n_markers} markers agree with the others' solution, "
                          f"min_markers = {p.min_markers}")
            elif not ba.rms(k) <= p.max_view_rms:
                bad[i] = f"reprojection RMS {ba.rms(k):.2f} px > max_view_rms = {p.max_view_rms}"
        if not bad or len(used) - len(bad) < p.min_views:
            return ba, used
        for i, reason in bad.items():
            records[i]["reason"] = reason
        used = [i for i in used if i not in bad]


def _initial_intrinsics(views: list[View], size: tuple[int, int], p) -> Intrinsics:
    """Initial intrinsics in OpenCV's convention (principal point 0.5 px less than ours)."""
    w, h = size
    nominal = next((v.camera for v in views if v.camera is not None), None)
    if p.fx:
        fx, fy = p.fx, p.fy or p.fx
    elif nominal is not None:
        fx, fy = nominal.fx, nominal.fy
    else:
        fx = fy = w / (2 * math.tan(math.radians(p.fov) / 2))
    cx = p.cx or (nominal.cx if nominal is not None else w / 2)
    cy = p.cy or (nominal.cy if nominal is not None else h / 2)
    return Intrinsics(fx * p.focal_scale, fy * p.focal_scale, cx - 0.5, cy - 0.5)


def validated(views: list[View], scale: float = 1.0) -> Result:
    """Given poses, checked: each a rigid transform, each image readable and of its camera's size."""
    records = []
    out = []
    for i, v in enumerate(views):
        rec = {"file": str(v.path), "split": v.split}
        if v.camera is None:
            raise UserError(f"calibrate: {v.path}: no pose given for this image")
        problem = rigid_problem(v.camera.c2w)  # the import's tolerance (views.from_transforms)
        if problem:
            raise UserError(f"calibrate: frame {i} ({v.path.name}): transform_matrix {problem}")
        img, reason = _read(v.path)
        if img is not None and (img.shape[1], img.shape[0]) != (v.camera.width, v.camera.height):
            reason = f"image is {img.shape[1]}x{img.shape[0]}, its camera {v.camera.width}x{v.camera.height}"
        cam = None
        if reason is None:
            c2w = v.camera.c2w.copy()
            c2w[:3, 3] *= scale
            cam = v.camera.with_pose(c2w)
            rec["status"] = "used"
        else:
            rec.update(status="rejected", reason=reason)
        records.append(rec)
        out.append(View(v.path, v.split, cam))
    return Result("known", out, {"method": "known", "scale": scale, "views": records})


def import_colmap(ctx, folder: Path, board_file: Path | None, p) -> Result:
    """Poses from a COLMAP text model, scaled and placed in the board's frame by the markers."""
    from pipeline.formats.colmap import read_model

    try:
        cameras, images, _points = read_model(folder)
    except (OSError, ValueError, IndexError) as e:
        raise UserError(f"calibrate (colmap): {e}") from None
    image_dir = Path(p.images) if p.images else next(
        (d for d in (folder / "images", folder.parent / "images", folder.parent.parent / "images") if d.is_dir()), folder)
    views, records = [], []
    for im in images:
        c = cameras.get(im.camera_id)
        if c is None:
            raise UserError(f"calibrate (colmap): image {im.name} uses camera {im.camera_id}, not in cameras.txt")
        k = c.intrinsics()
        w2c = im.world_to_camera()
        c2w = np.linalg.inv(w2c) @ OPENGL_TO_OPENCV
        # COLMAP measures pixels from the image corner, as we do: no half-pixel shift.
        views.append(View(resolve_image(image_dir / im.name), "train", Camera(c.width, c.height, k["fx"], k["fy"],
                                                                               k["cx"], k["cy"], c2w)))
        records.append({"file": im.name, "status": "used"})
    align = {"scale": p.scale, "aligned_to_board": False}
    if board_file is not None:
        align = _align_to_board(views, board_file, p)
    else:
        for v in views:
            c2w = v.camera.c2w.copy()
            c2w[:3, 3] *= p.scale
            v.camera = v.camera.with_pose(c2w)
    for v, r in zip(views, records):
        img, reason = _read(v.path)
        if reason:
            v.camera = None
            r.update(status="rejected", reason=reason)
    return Result("colmap", views, {"method": "colmap", "model": str(folder), **align, "views": records},
                  {k: v for k, v in align.items() if isinstance(v, (int, float))})


def _align_to_board(views: list[View], board_file: Path, p) -> dict:
    """Similarity that takes COLMAP's camera centres onto the board-frame centres PnP finds."""
    board = BoardSpec.load(board_file)
    detector = make_detector(board.dictionary)
    src, dst = [], []
    for v in views:
        img, _ = _read(v.path)
        if img is None:
            continue
        det = detect(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), board, detector)
        if det.n_markers < p.min_markers:
            continue
        cam = v.camera
        pose = initial_pose(det, Intrinsics(cam.fx, cam.fy, cam.cx - 0.5, cam.cy - 0.5))
        if pose is not None:
            src.append(cam.position)
            dst.append(-pose[:3, :3].T @ pose[:3, 3])
    if len(src) < 3:
        raise UserError(f"calibrate (colmap): markers seen in {len(src)} image(s); 3 are needed to put the model "
                        "in the board's frame (or leave `board` unset and give `scale`)")
    s, rot, t = similarity(np.array(src), np.array(dst))
    for v in views:
        c2w = v.camera.c2w.copy()
        c2w[:3, :3] = rot @ c2w[:3, :3]
        c2w[:3, 3] = s * rot @ c2w[:3, 3] + t
        v.camera = v.camera.with_pose(c2w)
    fit = np.linalg.norm(s * np.array(src) @ rot.T + t - np.array(dst), axis=1)
    return {"scale": float(s), "aligned_to_board": True, "views_with_markers": len(src),
            "alignment_rms_mm": float(1000 * np.sqrt((fit ** 2).mean()))}
