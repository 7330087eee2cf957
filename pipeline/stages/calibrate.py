"""Camera poses for the NeRF: from ArUco markers with bundle adjustment, or imported.

method "aruco": detect the board's markers in every image, initialise each camera by PnP,
then refine all poses (and, if asked, shared intrinsics) by robust bundle adjustment.
"aruco_features" (the default): as aruco, then the views it left out looked at again: the
board's markers searched for from the pose one decoded marker gives (those too small or too
oblique to decode, fitted and checked once their ids are known), and, for views the board still
cannot place, image features matched to the placed views, triangulated from them and the view
found by RANSAC PnP.
"known": poses given (robot kinematics, a fixed workcell, synthetic truth), validated.
"colmap": a COLMAP text model, put in metric scale and the board's frame when markers show.
"transforms": a NeRF-format dataset (instant-ngp, nerfstudio, Blender, Dex-NeRF).

Writes images/ (hard links, or undistorted copies), transforms.json (the train split),
transforms_train.json, transforms_test.json, report.json and metrics.json; and, where training
views were left out that have first guesses of their poses (aruco_features),
transforms_unplaced.json: those views, each frame's `guesses` (camera-to-world, best first) and
`reason`, for the train stage to place by its field.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np

from pipeline.engine.artifacts import Artifact, Outputs, read_json
from pipeline.engine.errors import UserError
from pipeline.formats.transforms import UNPLACED_FILE
from pipeline.engine.params import InputPath, NonNegativeFloat, NonNegativeInt, ParamError, PositiveFloat, PositiveInt, Range


@dataclass
class Params:
    method: Literal["aruco_features", "aruco", "known", "colmap", "transforms"] = "aruco_features"
    """How poses are found: from markers, given, or imported (see the module docstring)."""
    images: InputPath | None = None
    """A folder of photos, when they do not come from an input stage (aruco, colmap)."""
    dataset: InputPath | None = None
    """transforms / known: a transforms.json or a folder of transforms_{train,test}.json;
    colmap: the folder holding cameras.txt, images.txt and points3D.txt."""
    board: InputPath | None = None
    """The board description (marker ids and world corners); default: the board the input
    declares (a scene stage's)."""
    fx: NonNegativeFloat = 0.0
    """Initial focal length in pixels; 0 takes the input dataset's, else `fov`."""
    fy: NonNegativeFloat = 0.0
    """Initial vertical focal length; 0 takes fx."""
    cx: NonNegativeFloat = 0.0
    """Initial principal point x (pixel centres at +0.5); 0 takes the dataset's or the centre."""
    cy: NonNegativeFloat = 0.0
    """Initial principal point y."""
    fov: Annotated[float, Range(0, 180, lo_open=True, hi_open=True)] = 60.0
    """Horizontal field of view, degrees, when nothing else gives the focal length."""
    focal_scale: PositiveFloat = 1.0
    """Multiplies the initial focal lengths (1.03: start 3 % off, to exercise self-calibration)."""
    refine_focal: bool = True
    """aruco: refine the shared focal lengths fx, fy together with the poses."""
    refine_principal_point: bool = False
    """aruco: refine cx, cy too. Off by default: with a planar board the principal point trades
    off against the camera rotations, and freeing it cost pose accuracy in our tests."""
    distortion: bool = False
    """aruco: also estimate radial distortion k1, k2, and write undistorted images."""
    min_markers: PositiveInt = 2
    """A view needs at least this many board markers to be placed by them."""
    min_feature_inliers: PositiveInt = 30
    """aruco_features: a view placed by image features needs this many of them to agree."""
    min_views: PositiveInt = 8
    """Fail when fewer usable views than this remain (a NeRF of fewer views has too little to
    agree on)."""
    max_view_rms: PositiveFloat = 2.0
    """Reject a view whose reprojection RMS after adjustment exceeds this, pixels."""
    outlier_px: PositiveFloat = 1.0
    """Drop markers with a corner that reprojects further off than this, pixels (markers seen
    through glass are displaced as a whole)."""
    scale: PositiveFloat = 1.0
    """transforms / colmap without markers: metres per unit of the dataset."""
    test_every: NonNegativeInt = 0
    """For a folder of photos: every n-th goes to the test split (0: none)."""

    def check_params(self) -> None:
        if self.fy and not self.fx:
            raise ParamError("fy", "expected fx as well: fy is used only with fx (with fx = 0 both come from the "
                                 "dataset or fov)")
        if self.method == "colmap" and self.dataset is None:
            raise ParamError("dataset", "expected the folder with cameras.txt and images.txt: method = \"colmap\" "
                                      "needs it")


OUTPUTS = Outputs(
    views=Artifact("transforms.json", "the training views' calibrated cameras and images (a NeRF dataset)"),
    train_views=Artifact("transforms_train.json", "the training views' calibrated cameras and images"),
    test_views=Artifact("transforms_test.json", "the held-out views' calibrated cameras and images"),
    images=Artifact("images", "the placed views' images (linked or undistorted), NNNN.png"),
    unplaced=Artifact(UNPLACED_FILE, "training views left out, with first guesses of their poses", optional=True),
    report=Artifact("report.json", "every view's status (used or why not), the intrinsics, the images' sources",
                    read=read_json),
    metrics=Artifact("metrics.json", "views placed and rejected, the intrinsics, the errors against the truth",
                     read=read_json),
)


def run(ctx, p: Params) -> None:
    from pipeline.calibration import views as V

    source = ctx.upstream()[0] if ctx.input_names else None
    upstream = source.folder if source is not None else None
    board_file = p.board or (source.path("board") if source is not None and source.has("board") else None)
    if p.method != "colmap":
        if p.method in ("transforms", "known") and p.dataset is not None:
            views = V.from_transforms(p.dataset)
        elif p.images is not None:
            views = V.from_folder(p.images, p.test_every)
        elif upstream is not None:
            views = V.from_transforms(upstream, source.name)
        else:
            raise UserError(f"calibrate ({p.method}): no images; give an input stage, `images` or `dataset`")

    if p.method in ("aruco", "aruco_features"):
        from pipeline.calibration.solve import calibrate_with_markers

        if board_file is None:
            raise UserError("calibrate (aruco): no board description; set `board` or use an input that declares its "
                            "board (a scene stage)")
        result = calibrate_with_markers(ctx, views, board_file, p)
    elif p.method in ("known", "transforms"):
        from pipeline.calibration.solve import validated

        result = validated(views, p.scale if p.method == "transforms" else 1.0)
    else:
        from pipeline.calibration.solve import import_colmap

        if p.dataset is None:
            raise UserError("calibrate (colmap): set `dataset` to the folder with cameras.txt and images.txt")
        result = import_colmap(ctx, p.dataset, board_file, p)

    usable = [v for v in result.views if v.camera is not None]
    if len(usable) < p.min_views:
        from pipeline.calibration.solve import rejected_files

        raise UserError(f"calibrate: {len(usable)} usable view(s), fewer than min_views = {p.min_views}"
                        + (f": {rejected_files(result.report['views'])}" if result.report["views"] else ""))
    if len(usable) < len(result.views):
        from pipeline.calibration.solve import rejected_files

        ctx.warn(f"{len(result.views) - len(usable)} of {len(result.views)} views not registered, "
                 f"the rest go on: {rejected_files(result.report['views'], limit=8)}")
    # The box comes first from where the views came from (a dataset file or folder, or the input
    # stage), scaled as their poses are (method transforms' `scale`).
    own = p.dataset if p.method in ("transforms", "known") and p.dataset is not None else (
        None if p.images is not None or p.method == "colmap" else upstream)
    _write_dataset(ctx, usable, result, source,
                   _scene_box(own, [upstream, p.dataset], p.scale if p.method == "transforms" else 1.0))


def _write_dataset(ctx, usable, result, source, aabb) -> None:
    from pipeline.calibration.views import link_or_copy
    from pipeline.formats.transforms import UNPLACED_FILE, write_transforms

    out = ctx.out
    names, cams, splits = [], [], []
    for i, v in enumerate(usable):
        name = f"images/{i:04d}{v.path.suffix.lower()}"
        if result.undistorted is not None and i in result.undistorted:
            import cv2

            cv2.imwrite(str(out / name), result.undistorted[i])
        else:
            link_or_copy(v.path, out / name)
        names.append(name)
        cams.append(v.camera)
        splits.append(v.split)
    extra = {"calibration": result.method}
    if aabb is not None:
        extra["aabb"] = aabb
    train = [k for k, s in enumerate(splits) if s == "train"]
    test = [k for k, s in enumerate(splits) if s == "test"]
    for file, idx in (("transforms.json", train), ("transforms_train.json", train), ("transforms_test.json", test)):
        write_transforms(out / file, [cams[k] for k in idx], [names[k] for k in idx], extra)
    # Training views left out with first guesses of their poses: the train stage may place them
    # by its field (train's `place_unplaced`). Their images follow the placed views'.
    written = list(zip(names, usable))
    unplaced, unplaced_extra = [], []
    for i, v in enumerate(result.views):
        if v.camera is None and v.split == "train" and result.guesses.get(i):
            name = f"images/{len(written):04d}{v.path.suffix.lower()}"
            link_or_copy(v.path, out / name)
            written.append((name, v))
            unplaced.append(result.guesses[i][0])
            unplaced_extra.append({"reason": result.report["views"][i].get("reason", ""),
                                   "guesses": [g.c2w.tolist() for g in result.guesses[i]]})
    if unplaced:
        write_transforms(out / UNPLACED_FILE, unplaced, [n for n, _ in written[len(names):]],
                         dict(extra, poses="first guesses of views calibration could not place"), unplaced_extra)
    report = dict(result.report, written=[{"image": n, "source": str(v.path)} for n, v in written])
    (out / "report.json").write_text(json.dumps(report, indent=1))
    metrics = {"method": result.method, "views": len(usable), "rejected": len(result.views) - len(usable),
               "rejected_with_guesses": len(unplaced), **result.metrics}
    metrics.update(_errors_against_truth(usable, source))
    ctx.write_metrics(metrics)


def _scene_box(own, others, scale: float = 1.0) -> list | None:
    """The scene box ("aabb") the NeRF samples in, passed on from transforms files: those of
    `own` (the views' source: a transforms file, or a folder of them) first, its box multiplied
    by `scale` as the poses are; else the first of `others` (the input stage's folder, a dataset)
    that has one, as it is."""
    for source, factor in [(own, scale)] + [(o, 1.0) for o in others if o is not None and o != own]:
        if source is None:
            continue
        source = Path(source)
        files = [source] if source.is_file() else [source / n for n in ("transforms.json", "transforms_train.json")]
        for file in files:
            try:
                doc = json.loads(file.read_text()) if file.is_file() else None
            except (OSError, ValueError):
                doc = None
            aabb = doc.get("aabb") if isinstance(doc, dict) else None
            if aabb is not None:
                try:
                    return (np.asarray(aabb, dtype=np.float64) * factor).tolist() if factor != 1.0 else aabb
                except (ValueError, TypeError):
                    return aabb  # not numbers: the train stage says so
    return None


def _errors_against_truth(usable, source) -> dict:
    """Pose errors against the scene's true cameras, when the input declares them."""
    from pipeline.calibration.rigid import pose_errors
    from pipeline.formats.transforms import cameras_by_image

    if source is None or not source.has("true_cameras"):
        return {}
    truth = cameras_by_image(source.path("true_cameras"))
    pairs = [(v.camera, truth[v.path.resolve()]) for v in usable if v.path.resolve() in truth]
    if not pairs:
        return {}
    rot, dist = pose_errors([c.c2w for c, _ in pairs], [gt.c2w for _, gt in pairs])
    trans = 1000 * dist
    focal = [100 * abs(c.fx / gt.fx - 1) for c, gt in pairs]
    return {"rotation_error_deg_median": float(np.median(rot)), "rotation_error_deg_max": float(np.max(rot)),
            "translation_error_mm_median": float(np.median(trans)), "translation_error_mm_max": float(np.max(trans)),
            "focal_error_percent": float(np.median(focal))}
