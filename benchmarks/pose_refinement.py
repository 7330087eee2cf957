"""Camera refinement in training against known pose errors: every training view of a packed
dataset (benchmarks/pack_dataset.py) turned about its centre by up to DEG degrees and moved by up
to CM centimetres (uniform, random axes), its focal lengths guessed FOCAL off (a fraction), then
trained with the train stage's defaults, with or without `refine_poses`. Prints the pose errors
every 500 steps (as trained, after the rigid motion that best maps the cameras onto the truth,
and after the best similarity, BARF's measure), then the held-out PSNR on the true test poses
and after test-time alignment (BARF's protocol: each test pose fitted to its image with the
field frozen), and a last line of JSON. A pack with a calibrate stage's poses
(pack_dataset.py's third argument) starts from them instead of perturbing the truth.
Needs numpy and taichi only, so that it runs on the GPU machine too.

    python benchmarks/pose_refinement.py .gpudata/default.npz.xz --deg 1 --cm 1 [--refine 0] [--arch cuda]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from pack_dataset import load, sensor_depth_scores  # noqa: E402
from pipeline.calibration.rigid import frame_similarity, moved_by_similarity, similarity  # noqa: E402
from pipeline.calibration.rigid import pose_errors as rigid_pose_errors  # noqa: E402


def rotation(axis_angle: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotation matrices of (n, 3) axis-angle vectors (Rodrigues)."""
    theta = np.linalg.norm(axis_angle, axis=1)[:, None, None]
    k = np.zeros((len(axis_angle), 3, 3))
    x, y, z = (axis_angle / np.maximum(theta[:, :, 0], 1e-12)).T
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 0], k[:, 1, 2], k[:, 2, 0], k[:, 2, 1] = -z, y, z, -x, -y, x
    return np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * (k @ k)


def perturbed(true: np.ndarray, deg: float, cm: float, seed: int) -> np.ndarray:
    """Camera-to-world poses each turned about its centre by up to `deg` and moved up to `cm`."""
    rng = np.random.default_rng(100 + seed)
    n = len(true)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    shift = rng.normal(size=(n, 3))
    shift *= rng.uniform(0, cm / 100, (n, 1)) / np.linalg.norm(shift, axis=1, keepdims=True)
    out = true.copy()
    out[:, :3, :3] = rotation(axes * np.radians(rng.uniform(0, deg, (n, 1)))) @ true[:, :3, :3]
    out[:, :3, 3] += shift
    return out


def aligned(c2w: np.ndarray, true: np.ndarray) -> np.ndarray:
    """`c2w` moved by the rigid motion that best maps its camera centres onto the truth's."""
    a0, b0 = c2w[:, :3, 3].mean(0), true[:, :3, 3].mean(0)
    u, _, vt = np.linalg.svd((c2w[:, :3, 3] - a0).T @ (true[:, :3, 3] - b0))
    r = (u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt).T
    out = c2w.copy()
    out[:, :3, :3] = r @ c2w[:, :3, :3]
    out[:, :3, 3] = (c2w[:, :3, 3] - a0) @ r.T + b0
    return out


def similar(c2w: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, float]:
    """`c2w` moved by the similarity (scale too) that best maps its camera centres onto the
    truth's, BARF's measure of a refinement whose frame nothing fixes, and that scale."""
    fit = similarity(c2w[:, :3, 3], true[:, :3, 3])
    return moved_by_similarity(c2w, *fit), fit[0]


def pose_errors(c2w: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per view: degrees between the rotations, millimetres between the centres."""
    rot, dist = rigid_pose_errors(c2w, true)
    return rot, 1000 * dist


def summary(c2w: np.ndarray, true: np.ndarray) -> dict:
    rot, mm = pose_errors(c2w, true)
    return {"rot_median": float(np.median(rot)), "rot_max": float(rot.max()), "mm_median": float(np.median(mm)),
            "mm_max": float(mm.max())}


def shown(s: dict) -> str:
    return (f"rotation median {s['rot_median']:.3f}, max {s['rot_max']:.3f} deg; "
            f"translation median {s['mm_median']:.2f}, max {s['mm_max']:.2f} mm")


def stage_settings(aabb, iterations: int, seed: int, **overrides):
    """(FieldConfig, TrainConfig) of the train stage's defaults at a CPU-sized step (16 384
    samples), with `overrides` (TrainConfig fields) on top."""
    from pipeline.nerf.field import FieldConfig, box_aspect
    from pipeline.nerf.trainer import TrainConfig
    from pipeline.stages.train import Params

    st = Params()
    field = FieldConfig(8, 2, 16, 16, 1024, 32, box_aspect(aabb))
    settings = dict(iterations=iterations, target_samples=16384, max_rays=8192, seed=seed,
                    occupancy_warmup=st.occupancy_warmup, occupancy_rewarm=st.occupancy_rewarm,
                    distortion=st.distortion, distortion_cap=st.distortion_cap, distortion_ramp=st.distortion_ramp,
                    near_plane=st.near_plane, opaque_floor=st.opaque_floor, pose_lr=st.pose_lr,
                    pose_pivot=st.pose_pivot, pose_delay=st.pose_delay, hold_pose_frame=st.hold_pose_frame)
    settings.update(overrides)
    return field, TrainConfig(**settings)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("pack")
    ap.add_argument("--deg", type=float, default=1.0)
    ap.add_argument("--cm", type=float, default=1.0)
    ap.add_argument("--focal", type=float, default=0.0, help="focal-length guess off by this fraction")
    ap.add_argument("--iterations", type=int, default=5000)
    ap.add_argument("--refine", type=int, default=1)
    ap.add_argument("--pose-lr", type=float, help="default: the train stage's")
    ap.add_argument("--pivot", type=float, help="default: the train stage's pose_pivot")
    ap.add_argument("--level-ramp", type=float, default=0.0)
    ap.add_argument("--focal-lr", type=float, default=1e-3)
    ap.add_argument("--pose-delay", type=float, help="default: the train stage's pose_delay")
    ap.add_argument("--align-steps", type=int, help="default: the train stage's align_test_steps")
    ap.add_argument("--hold-frame", type=int, help="hold_pose_frame (default: the train stage's)")
    ap.add_argument("--polish", nargs="*", default=[], metavar="STEPS:LR",
                    help="after training, fit the training views' refined poses with the field frozen, "
                         "STEPS steps at learning rate LR, each setting from the refined poses")
    ap.add_argument("--save", help="write the poses (start, truth, refined, polished) to this .npz")
    ap.add_argument("--plain-frame", action="store_true",
                    help="hold the frame by an equal-weight fit (frame_similarity's first iteration), not the robust one")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--samples", type=int, default=16384,
                    help="samples a step (the train stage's: 16 384 on the CPU, 262 144 on CUDA)")
    ap.add_argument("--arch", default="cpu")
    args = ap.parse_args()
    if args.plain_frame:
        import functools

        import pipeline.calibration.rigid as rigid

        rigid.frame_similarity = functools.partial(rigid.frame_similarity, iterations=1)
    import taichi as ti

    ti.init(arch=getattr(ti, args.arch), offline_cache=True, log_level=ti.ERROR, random_seed=0)
    from pipeline.nerf.evaluation import psnr
    from pipeline.nerf.trainer import Trainer, Views
    from pipeline.stages.train import Params

    d = load(args.pack)
    true = d["train_c2w"].astype(np.float64)
    calibrated = "start_c2w" in d  # a calibrate stage's poses to start from (pack_dataset.py)
    if calibrated and (args.deg or args.cm or args.focal):
        raise SystemExit("a pack with calibrated poses starts from them: --deg 0 --cm 0 --focal 0")
    start = d["start_c2w"].astype(np.float64) if calibrated else perturbed(true, args.deg, args.cm, args.seed)
    print("calibrated:" if calibrated else "perturbed:", shown(summary(start, true)), flush=True)
    st = Params()
    given = {"pose_lr": args.pose_lr or None, "pose_pivot": args.pivot, "pose_delay": args.pose_delay,
             "hold_pose_frame": None if args.hold_frame is None else bool(args.hold_frame)}
    field, cfg = stage_settings(d["aabb"], args.iterations, args.seed, refine_poses=bool(args.refine),
                                level_ramp=args.level_ramp, refine_focal=bool(args.refine) and args.focal != 0,
                                focal_lr=args.focal_lr, target_samples=args.samples,
                                max_rays=max(8192, args.samples // 4),
                                **{k: v for k, v in given.items() if v is not None})
    intrinsics = d["start_intrinsics" if calibrated else "train_intrinsics"].astype(np.float64).copy()
    intrinsics[:, :2] *= 1 + args.focal
    views = Views(d["train_images"].astype(np.float32) / 255, start.astype(np.float32), intrinsics.astype(np.float32))
    trainer = Trainer(field, cfg, views, d["aabb"])
    t0 = time.perf_counter()
    for it in range(1, args.iterations + 1):
        trainer.step(want_loss=False)
        if args.refine and it % 500 == 0:
            c2w = trainer.refined_c2w()
            focal = f"; focal {100 * (trainer.poses.focal_scale() * (1 + args.focal) - 1):+.2f} %" if args.focal else ""
            print(f"{it}: {shown(summary(c2w, true))} | aligned: {shown(summary(aligned(c2w, true), true))} | "
                  f"similar: {shown(summary(similar(c2w, true)[0], true))}{focal}; "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
    seconds = time.perf_counter() - t0
    test = d["test_images"].astype(np.float32) / 255
    test_c2w = d["test_c2w"].astype(np.float64)
    test_intr = d["test_intrinsics"].astype(np.float64)

    def scores(c2w, intr):
        return [psnr(trainer.render_view(c2w[k], intr[k], test.shape[2], test.shape[1])[0], test[k])
                for k in range(len(test))]

    given = scores(test_c2w, test_intr)
    saved = {"start": start, "true": true}
    result = {"pack": args.pack, "seed": args.seed, "samples": args.samples, "deg": args.deg, "cm": args.cm, "focal": args.focal,
              "refine": args.refine, "pose_lr": cfg.pose_lr, "pivot": cfg.pose_pivot, "pose_delay": cfg.pose_delay,
              "level_ramp": args.level_ramp, "hold_frame": cfg.hold_pose_frame,
              "iterations": args.iterations, "train_seconds": seconds, "start": summary(start, true),
              "psnr_true_test_poses": float(np.mean(given))}
    print(f"held-out PSNR on the true test poses: {np.mean(given):.2f} dB", flush=True)
    if "sensor_camera" in d:  # the depth sensor's threshold depth, its camera placed by the truth
        depth = sensor_depth_scores(trainer, field, d)
        result["threshold_glass_median_mm"] = depth["threshold"]["median_abs_error_mm_transparent"]
        result["threshold_glass_false_surfaces"] = depth["threshold"]["false_surface_fraction_transparent"]
        glass = result["threshold_glass_median_mm"]
        print("threshold depth on the glass: " + ("no depth on it" if glass is None else f"median error {glass:.2f} mm"),
              flush=True)
    if args.refine:
        c2w = trainer.refined_c2w()
        saved["refined"] = c2w
        moved, scale = similar(c2w, true)
        result.update(refined=summary(c2w, true), refined_aligned=summary(aligned(c2w, true), true),
                      refined_similar=summary(moved, true), similarity_scale=scale)
        for spec in args.polish:
            steps, lr = spec.split(":")
            t1 = time.perf_counter()
            polished, _ = trainer.align_views(Views(views.images, c2w.astype(np.float32),
                                                    trainer.refined_intrinsics().astype(np.float32)),
                                              int(steps), float(lr), in_field_frame=True)
            took = time.perf_counter() - t1
            raw, alike = summary(polished, true), summary(similar(polished, true)[0], true)
            saved[f"polished_{spec}"] = polished
            result[f"polished_{spec}"] = dict(raw=raw, similar=alike, seconds=took)
            print(f"polished ({steps} steps at {lr}, {took:.0f} s): {shown(raw)} | similar: {shown(alike)}",
                  flush=True)
        if args.focal:
            result["focal_error_percent"] = 100 * (trainer.poses.focal_scale() * (1 + args.focal) - 1)
        steps = st.align_test_steps if args.align_steps is None else args.align_steps
        guessed = test_intr.copy()
        guessed[:, :2] *= 1 + args.focal  # the test views' focal lengths guessed as the training views'
        first = test_c2w
        if calibrated:
            guessed[:, :2] = intrinsics[0, :2]  # as calibrated
            # The test views start in the calibrated frame, as calibrate's own test poses do (the
            # pack holds the truth only): the truth moved by the similarity from the true training
            # cameras to the calibrated ones. From the truth itself they would start off the
            # field's frame by the board's frame error (0.07 % in scale on layout 2).
            first = moved_by_similarity(test_c2w, *frame_similarity(true, start))
        fitted, fitted_intr = trainer.align_views(Views(test, first.astype(np.float32), guessed.astype(np.float32)),
                                                  steps)
        after = scores(fitted, fitted_intr)
        result.update(psnr_aligned_test_poses=float(np.mean(after)), test_alignment=summary(fitted, test_c2w))
        print(f"held-out PSNR after test-time alignment ({steps} steps): {np.mean(after):.2f} dB; "
              f"aligned test poses against the truth: {shown(summary(fitted, test_c2w))}", flush=True)
    if args.save:
        np.savez(args.save, **saved)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
