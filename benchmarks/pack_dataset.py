"""Pack a scene stage's dataset into one compressed .npz for a machine without OpenCV (the lent
GPU machine): train and test images (uint8), cameras, the scene box, and the test views'
ground-truth depth and masks, and the depth sensor's camera with its truth.

    python benchmarks/pack_dataset.py outputs/dexnerf/scene .gpudata/scene.npz
    python benchmarks/pack_dataset.py outputs/dexnerf/scene .gpudata/scene.npz.xz   # LZMA: about 25 % smaller
    python benchmarks/pack_dataset.py outputs/dexnerf/scene .gpudata/cal.npz.xz outputs/dexnerf/calibrate

With a calibrate stage's folder as well, the training views are the ones it placed, their poses
and intrinsics as it placed them (start_c2w, start_intrinsics) beside the truth (train_c2w), for
benchmarks/pose_refinement.py to refine from.

A name ending in .xz is the same arrays, stored uncompressed and then LZMA-compressed as a whole
(a call to the GPU carries at most 64 MiB); `load` reads either.
"""

from __future__ import annotations

import io
import lzma
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from pipeline.formats.transforms import read_transforms  # noqa: E402


def main(src: str, dst: str, calibrated: str | None = None) -> None:
    import cv2

    root = Path(src)
    out = {}
    for split in ("train", "test"):
        cams, files, doc = read_transforms(root / f"transforms_{split}.json")
        if split == "train" and calibrated:
            placed = _placed(Path(calibrated))
            keep = [k for k, f in enumerate(files) if f.name in placed]
            cams, files = [cams[k] for k in keep], [files[k] for k in keep]
            out["start_c2w"] = np.stack([placed[f.name].c2w for f in files]).astype(np.float32)
            out["start_intrinsics"] = np.array([[c.fx, c.fy, c.cx, c.cy] for c in (placed[f.name] for f in files)],
                                               np.float32)
        out[f"{split}_images"] = np.stack([cv2.imread(str(f))[..., ::-1] for f in files])
        out[f"{split}_c2w"] = np.stack([c.c2w for c in cams]).astype(np.float32)
        out[f"{split}_intrinsics"] = np.array([[c.fx, c.fy, c.cx, c.cy] for c in cams], np.float32)
        out["aabb"] = np.asarray(doc["aabb"], np.float32)
        if split == "test":
            out["test_depth_first"] = np.stack([np.load(root / "gt" / "depth" / f"{f.stem}.npy") for f in files])
            out["test_depth_opaque"] = np.stack([np.load(root / "gt" / "depth_opaque" / f"{f.stem}.npy") for f in files])
    sensor = root / "sensor"
    if (sensor / "camera.json").is_file():  # the depth camera's view and its truth, for depth timing and scores
        out["sensor_camera"] = np.array((sensor / "camera.json").read_text())
        for name in ("gt_depth", "gt_depth_opaque", "depth"):
            out[f"sensor_{name}"] = np.load(sensor / f"{name}.npy").astype(np.float32)
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    if dst.endswith(".xz"):
        buffer = io.BytesIO()
        np.savez(buffer, **out)
        Path(dst).write_bytes(lzma.compress(buffer.getvalue(), preset=6))
    else:
        np.savez_compressed(dst, **out)
    print(dst, f"{Path(dst).stat().st_size / 2**20:.1f} MiB")


def _placed(folder: Path) -> dict:
    """Scene image name -> the camera the calibrate stage in `folder` placed it with (its
    report.json says which scene image each of its images is)."""
    import json

    cams, files, _ = read_transforms(folder / "transforms_train.json")
    source = {w["image"]: Path(w["source"]).name for w in json.loads((folder / "report.json").read_text())["written"]}
    return {source[f.relative_to(folder).as_posix()]: c for c, f in zip(cams, files)}


def load(path: str | Path):
    """The packed arrays of `path` (.npz, or .npz.xz), as np.load gives them."""
    if str(path).endswith(".xz"):
        return np.load(io.BytesIO(lzma.decompress(Path(path).read_bytes())))
    return np.load(path)


def sensor_depth_scores(trainer, field_cfg, d) -> dict:
    """The depth sensor's view of the trained field (DepthRenderer's defaults: m = 15 per metre)
    against the pack's truth: for "threshold" and "vanilla", the depth errors on the glass and
    over the whole image (pipeline/nerf/depth_errors.py); "depths": the two maps. The pack is in
    metres."""
    import json
    from dataclasses import asdict

    from pipeline.cameras import Camera
    from pipeline.nerf.depth_errors import depth_errors
    from pipeline.nerf.depth_renderer import DensityModel, DepthConfig, DepthRenderer

    state = trainer.state()
    state["config"] = np.array(json.dumps({"field": asdict(field_cfg), "metres_per_unit": 1.0}))
    camera = Camera.from_json(json.loads(str(d["sensor_camera"])))
    out = DepthRenderer(DensityModel.from_state(state), DepthConfig()).render(camera)
    first, opaque = d["sensor_gt_depth"].astype(np.float32), d["sensor_gt_depth_opaque"].astype(np.float32)
    scores = {"depths": {m: out[m] for m in ("threshold", "vanilla")}}
    for method in ("threshold", "vanilla"):
        e = depth_errors(out[method], first, opaque)
        scores[method] = {k: e[k] for k in ("median_abs_error_mm_transparent", "false_surface_fraction_transparent",
                                             "see_through_fraction_transparent", "hole_fraction_transparent",
                                             "median_abs_error_mm_all", "missing_fraction_all")}
    return scores


if __name__ == "__main__":
    main(*sys.argv[1:4])
