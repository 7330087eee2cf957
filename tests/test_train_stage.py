"""The train stage end to end on a tiny scene: it learns, writes its model and metrics, and
refuses bad data before training."""

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
from conftest import PLAIN_TRAINING

STAGES = """
[pipeline]
name = "t"
device = "cpu"

[stages.scene]
kind = "scene"
objects = [{ shape = "tumbler" }]
layout = "singulated"
spp = 1
[stages.scene.sensor]
enabled = false
[stages.scene.cameras]
width = 64
height = 48
elevations = [35.0, 60.0]
per_ring = [10, 6]
test_every = 8

[stages.train]
kind = "train"
inputs = ["scene"]
iterations = 300
target_samples = 8192
levels = 4
log2_table = 12
max_resolution = 128
hidden = 16
occupancy_cell = 0.02
occupancy_warmup = 32
checkpoints = [50]
"""


def _rerun_entities(project) -> set[str]:
    """The entity paths in the run's recording, outputs/t.rrd."""
    from rerun.chunk import RrdReader

    summary = RrdReader(project.root / "outputs" / "t.rrd").stream().collect().summary()
    return {line.split()[0] for line in summary.splitlines()}


@pytest.mark.slow
def test_train_learns_and_writes_model_and_metrics(project):
    project.stages(STAGES)
    code, _, err = project.cli("run")
    assert code == 0, err
    art = project.root / "outputs" / "t" / "train"
    metrics = json.loads((art / "metrics.json").read_text())
    curve = metrics["loss_curve"]
    assert curve[0][0] == 1 and curve[-1][0] == 300
    first, last = np.mean([l for _, l in curve[:2]]), np.mean([l for _, l in curve[-3:]])
    assert last < 0.5 * first  # it learns
    assert metrics["psnr_test"] > 14 and len(metrics["psnr_test_per_view"]) == 2
    assert 0.3 < metrics["ssim_test"] < 1 and len(metrics["ssim_test_per_view"]) == 2
    assert metrics["test_views"] == 2
    # Wall-clock values live in the manifest, not in the artifact (they would defeat early cutoff).
    assert not any("second" in k for k in metrics)
    timings = json.loads((art / ".pipeline.json").read_text())["timings"]
    assert timings["training"] > 0 and set(timings) == {"training", "setup and compile"}
    assert np.isfinite(metrics["expected_depth_error_opaque_median_mm"])
    model = np.load(art / "model.npz")
    assert model["field/table"].shape == (4, 4096, 2) and np.all(np.isfinite(model["field/density_w1"]))
    assert json.loads(str(model["config"]))["iteration"] == 300
    assert (art / "checkpoints" / "model_00050.npz").exists()
    assert cv2.imread(str(art / "test" / "000.png")).shape == (48, 64, 3)
    entities = _rerun_entities(project)
    assert {"/train/loss", "/train/psnr_train", "/train/preview", "/train/test/render", "/train/occupancy"} <= entities


def test_images_that_do_not_match_their_cameras_are_refused(project):
    project.stages(STAGES)
    assert project.cli("run", "--rerun", "off", "--until", "scene")[0] == 0
    scene = project.root / "outputs" / "t" / "scene"
    bad = project.root / "bad"
    bad.mkdir()
    doc = json.loads((scene / "transforms_train.json").read_text())
    for f in doc["frames"]:
        img = cv2.imread(str(scene / f["file_path"]))
        (bad / f["file_path"]).parent.mkdir(exist_ok=True)
        cv2.imwrite(str(bad / f["file_path"]), cv2.resize(img, (32, 24)) if f is doc["frames"][1] else img)
    (bad / "transforms_train.json").write_text(json.dumps(doc))
    project.stages(STAGES.replace('inputs = ["scene"]', 'inputs = ["data"]') +
                   f'\n[stages.data]\nkind = "calibrate"\nmethod = "known"\ndataset = "{bad}"\nmin_views = 1\n')
    # The mismatched view is left out (this dataset has no test split: train would go on with the rest).
    code, _, err = project.cli("run", "--rerun", "off", "--until", "data")
    assert code == 0 and "Traceback" not in err, err
    assert "image is 32x24, its camera 64x48" in (project.root / "outputs" / "t" / "data" / "report.json").read_text()
    kept = json.loads((project.root / "outputs" / "t" / "data" / "transforms_train.json").read_text())["frames"]
    assert len(kept) == len(doc["frames"]) - 1


@pytest.mark.slow
def test_cut_out_rgba_images_train_on_random_backgrounds(project):
    """A dataset of RGBA cut-outs (Blender's NeRF format): the object on a transparent
    background. Each ray gets a random background colour, so the field learns nothing where
    alpha is 0, and the held-out views, scored on white, come out white around the object."""
    project.stages(STAGES)
    assert project.cli("run", "--rerun", "off", "--until", "scene")[0] == 0
    scene = project.root / "outputs" / "t" / "scene"
    cut = project.root / "cut"
    (cut / "images").mkdir(parents=True)
    masks = {}
    for split in ("train", "test"):
        doc = json.loads((scene / f"transforms_{split}.json").read_text())
        for f in doc["frames"]:
            img = cv2.imread(str(scene / f["file_path"]))
            stem = f["file_path"].split("/")[-1].split(".")[0]
            mask = cv2.imread(str(scene / "gt" / "mask" / f"{stem}.png"), cv2.IMREAD_UNCHANGED) > 0
            masks[stem] = mask
            cv2.imwrite(str(cut / f["file_path"]), np.dstack([img, np.where(mask, 255, 0).astype(np.uint8)]))
        (cut / f"transforms_{split}.json").write_text(json.dumps(doc))
    project.stages(STAGES.replace('inputs = ["scene"]', 'inputs = ["data"]') +
                   f'\n[stages.data]\nkind = "calibrate"\nmethod = "known"\ndataset = "{cut}"\nmin_views = 1\n')
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    art = project.root / "outputs" / "t" / "train"
    model = np.load(art / "model.npz")
    assert np.all(model["env"] == 0.5)  # no environment to learn: it keeps its initial grey
    metrics = json.loads((art / "metrics.json").read_text())
    assert metrics["psnr_test"] > 16
    render = cv2.imread(str(art / "test" / "000.png")).astype(np.float32) / 255
    test_doc = json.loads((cut / "transforms_test.json").read_text())
    stem = test_doc["frames"][0]["file_path"].split("/")[-1].split(".")[0]
    background = ~cv2.dilate(masks[stem].astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert background.mean() > 0.5
    assert render[background].mean() > 0.9  # white: no geometry painted where alpha was 0


@pytest.mark.slow
def test_divergence_stops_training_naming_the_step(project):
    """A learning rate that blows the parameters up: training stops with a clear error that
    names the step, and leaves no model behind."""
    project.stages(STAGES.replace("iterations = 300", "iterations = 300\nlr = 1e30"))
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 2 and "Traceback" not in err
    assert "train: diverged" in err and "at step" in err
    assert not (project.root / "outputs" / "t" / "train").exists()


def test_a_capture_too_large_to_index_is_refused_in_one_line(project, monkeypatch):
    """More training pixels than the 32-bit pixel order holds (here the bound lowered below the
    test scene's fourteen 64 x 48 views): a one-line error naming the dataset, and no train
    folder left."""
    from pipeline.nerf import trainer

    monkeypatch.setattr(trainer, "MAX_PIXELS", 1000)
    project.stages(STAGES)
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 2 and "Traceback" not in err
    assert "transforms_train.json" in err and "more than a 32-bit index holds" in err
    assert not (project.root / "outputs" / "t" / "train").exists()


def test_a_negative_distortion_weight_is_refused(project):
    project.stages(STAGES.replace("iterations = 300", "iterations = 300\ndistortion = -0.1"))
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 2 and "Traceback" not in err
    assert "[stages.train] distortion: expected number >= 0, got number -0.1" in err


@pytest.mark.slow
def test_the_distortion_term_streams_to_rerun_beside_the_loss(project):
    project.stages(STAGES.replace("iterations = 300", "iterations = 20\ndistortion = 0.05")
                   .replace("checkpoints = [50]", "checkpoints = []"))
    code, _, err = project.cli("run")
    assert code == 0, err
    entities = _rerun_entities(project)
    assert {"/train/loss", "/train/distortion"} <= entities


def test_the_train_stage_itself_refuses_images_that_do_not_match_their_cameras(tmp_path):
    """Its own check, for input stages that do not check (calibrate's is tested above)."""
    from pipeline.cameras import Camera, look_at
    from pipeline.engine.errors import UserError
    from pipeline.formats.transforms import write_transforms
    from pipeline.stages.train import _load_views

    cams = [Camera(64, 48, 50.0, 50.0, 32.0, 24.0, look_at((0.5, 0.0, 0.4), (0.0, 0.0, 0.0))) for _ in range(2)]
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "0.png"), np.zeros((48, 64, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "images" / "1.png"), np.zeros((24, 32, 3), np.uint8))
    write_transforms(tmp_path / "transforms_train.json", cams, ["images/0.png", "images/1.png"])
    with pytest.raises(UserError, match=r"1\.png is 32x24 but its camera in transforms_train.json is 64x48"):
        _load_views(tmp_path / "transforms_train.json")


@pytest.mark.slow
def test_early_stop_makes_no_check_while_the_occupancy_grid_is_rewarmed(project):
    # 300 steps, rewarms of 32 steps from 60, 120, 180 and 240 (the default fifth): the check at
    # 80 falls in one (its bitfield holds every cell) and is not made.
    project.stages(STAGES.replace("checkpoints = [50]", "checkpoints = [50]\nearly_stop_every = 40\nearly_stop_change = 1.0"))
    code, _, err = project.cli("run")
    assert code == 0, err
    metrics = json.loads((project.root / "outputs" / "t" / "train" / "metrics.json").read_text())
    assert [c[0] for c in metrics["early_stop"]["checks"]] == [120, 160]
    assert metrics["early_stop"]["stopped_at"] == 160


@pytest.mark.slow
def test_early_stop_ends_training_once_the_overhead_depth_has_settled(project):
    # A change share of 1 counts every check as settled: the first check has nothing to compare
    # with, the next two settle, so training stops at the third check. No rewarm of the occupancy
    # grid (no check is made during one, and at 300 steps they would cover half the training).
    project.stages(STAGES.replace("checkpoints = [50]", "checkpoints = [50]\nearly_stop_every = 40\nearly_stop_change = 1.0"
                                  "\noccupancy_rewarm = 0"))
    code, _, err = project.cli("run")
    assert code == 0, err
    art = project.root / "outputs" / "t" / "train"
    metrics = json.loads((art / "metrics.json").read_text())
    assert metrics["iterations"] == 120 and metrics["early_stop"]["stopped_at"] == 120
    assert [c[0] for c in metrics["early_stop"]["checks"]] == [80, 120]
    assert all(0 <= c[1] <= 1 for c in metrics["early_stop"]["checks"])
    assert json.loads(str(np.load(art / "model.npz")["config"]))["iteration"] == 120
    assert metrics["loss_curve"][-1][0] <= 120


@pytest.mark.slow
def test_metrics_carry_the_failure_signals(project):
    project.stages(STAGES)
    code, _, err = project.cli("run")
    assert code == 0, err
    health = json.loads((project.root / "outputs" / "t" / "train" / "metrics.json").read_text())["health"]
    assert 0 <= health["footprint"] <= 1 and 0 <= health["floor_coverage"] <= 1
    assert isinstance(health["warnings"], list) and "psnr_test_spread_db" not in health  # 2 held-out views: too few


def _field_on_true_poses(project, **settings):
    """The tiny scene's training views, its box, and a small field trained 600 steps on the true
    poses (with TrainConfig `settings`): (views, box, field config, train config, trainer)."""
    import taichi as ti

    from pipeline.formats.transforms import usable_box
    from pipeline.nerf.field import FieldConfig, box_aspect
    from pipeline.nerf.trainer import TrainConfig, Trainer
    from pipeline.stages.train import _load_views

    project.stages(STAGES.replace("iterations = 300", "iterations = 10").replace("checkpoints = [50]", ""))
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    ti.init(arch=ti.cpu, offline_cache=True, log_level=ti.ERROR, random_seed=0)
    views, doc, _ = _load_views(project.root / "outputs" / "t" / "scene" / "transforms_train.json", need_box=True)
    box = usable_box(doc)
    field = FieldConfig(4, 2, 12, 16, 128, 16, aspect=box_aspect(box))
    cfg = TrainConfig(iterations=600, target_samples=8192, max_rays=8192, occupancy_cell=0.02,
                      **dict(PLAIN_TRAINING, occupancy_warmup=32))
    truth = Trainer(field, replace(cfg, **settings), views, box)
    for _ in range(600):
        truth.step(want_loss=False)
    return views, box, field, cfg, truth


def _turned(c2w: np.ndarray, degrees: float, metres: float, seed: int = 0) -> np.ndarray:
    """Every camera turned about its centre by `degrees` and moved by `metres` (random axes)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(len(c2w), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    moved = np.array(c2w, np.float64)
    moved[:, :3, :3] = Rotation.from_rotvec(np.radians(degrees) * axes).as_matrix() @ moved[:, :3, :3]
    moved[:, :3, 3] += metres * np.roll(axes, 1, axis=1)
    return moved


def _pixel_error(c2w, true_c2w, intrinsics, box) -> float:
    """Median over views of the median distance, pixels, between the images of points in the
    box through the cameras `c2w` and through the true ones."""
    points = np.random.default_rng(1).uniform(box[0], box[1], (300, 3))
    per_view = []
    for k in range(len(c2w)):
        seen = []
        for pose, intr in ((c2w[k], intrinsics[k]), (true_c2w[k], intrinsics[k])):
            w2c = np.linalg.inv(pose)
            cam = points @ w2c[:3, :3].T + w2c[:3, 3]
            seen.append(intr[:2] * cam[:, :2] / -cam[:, 2:])
        per_view.append(np.median(np.linalg.norm(seen[0] - seen[1], axis=1)))
    return float(np.median(per_view))


def _trained_on(views, box, field, cfg, truth, c2w, intrinsics=None):
    """A trainer of `cfg` on the views with poses `c2w` (and `intrinsics`), starting from the
    field `truth` trained on the true ones."""
    from pipeline.nerf.trainer import Trainer, Views

    trainer = Trainer(field, cfg, Views(views.images, c2w.astype(np.float32),
                                        views.intrinsics if intrinsics is None else intrinsics), box)
    trainer.field.load_state(truth.field.state())
    trainer.env.from_numpy(truth.env.to_numpy())
    return trainer


@pytest.mark.slow
def test_pose_refinement_walks_perturbed_cameras_back(project):
    """A field trained on the true poses, then trained on with every view's camera turned by 2
    degrees about its centre and moved by 2 cm: the refinement brings the cameras back, as the
    scene's points project through them (a turn and a sideways move look alike on a shallow
    scene, so the pixels, not the angles, are what it recovers first). At pose_lr 3e-4 the
    cameras come from 3.9 px off to 2.4 px (2.5 at 2e-4); at 5e-4, with numpy 2.4 / scipy 1.17 /
    Warp 1.20, they wandered off to 4.6 px (Adam's steps too long for this small field)."""
    views, box, field, cfg, truth = _field_on_true_poses(project)
    moved = _turned(views.c2w, 2.0, 0.02)
    refined = _trained_on(views, box, field, replace(cfg, refine_poses=True, pose_lr=3e-4, pose_delay=0.0), truth,
                          moved)
    for _ in range(400):
        refined.step(want_loss=False)
    before = _pixel_error(moved, views.c2w, views.intrinsics, box)
    after = _pixel_error(refined.refined_c2w(), views.c2w, views.intrinsics, box)
    assert before > 3.0
    assert after < 0.75 * before, (before, after)


@pytest.mark.slow
def test_focal_refinement_corrects_a_wrong_focal_length(project):
    """Focal lengths guessed 6 % long on every view, poses true: the shared focal correction
    takes at least half the error away in 400 steps (a move along the optical axis looks much
    like a zoom, so the poses take some of it at first)."""
    views, box, field, cfg, truth = _field_on_true_poses(project)
    guessed = np.array(views.intrinsics, np.float64)
    guessed[:, :2] *= 1.06
    settings = replace(cfg, refine_poses=True, refine_focal=True, pose_lr=5e-4, pose_delay=0.0)
    trainer = _trained_on(views, box, field, settings, truth, np.asarray(views.c2w), guessed.astype(np.float32))
    for _ in range(400):
        trainer.step(want_loss=False)
    error = trainer.refined_intrinsics()[:, 0] / views.intrinsics[:, 0] - 1
    assert np.allclose(error, error[0]) and abs(error[0]) < 0.03, error[0]


@pytest.mark.slow
def test_test_time_alignment_fits_held_out_poses_to_the_field(project):
    """align_views moves held-out cameras, turned 1.5 degrees and moved 1.5 cm, towards the
    poses the field was trained in, with the field left as it was."""
    from pipeline.nerf.trainer import Views

    views, box, field, cfg, trainer = _field_on_true_poses(project, refine_poses=True, pose_lr=1e-7, hold_pose_frame=False)
    before_state = trainer.field.state()
    before_grads = {name: g.to_numpy() for name, g in trainer.field.grads.items()}
    held = slice(0, 4)
    moved = _turned(views.c2w[held], 1.5, 0.015, seed=3)
    c2w, intr = trainer.align_views(Views(views.images[held], moved.astype(np.float32), views.intrinsics[held]),
                                    steps=200)
    for name, values in trainer.field.state().items():
        np.testing.assert_array_equal(values, before_state[name])
    for name, g in trainer.field.grads.items():  # the field's own gradients are not touched
        np.testing.assert_array_equal(g.to_numpy(), before_grads[name])
    np.testing.assert_allclose(intr, views.intrinsics[held], rtol=1e-5)
    before = _pixel_error(moved, views.c2w[held], views.intrinsics[held], box)
    after = _pixel_error(c2w, views.c2w[held], views.intrinsics[held], box)
    assert after < 0.5 * before, (before, after)


class _QuietContext:
    """What _place_unplaced asks of a stage's context: progress bars and warnings (kept)."""

    def __init__(self):
        self.warnings = []

    def progress(self, total, label):
        import contextlib

        class Bar:
            def advance(self, n=1):
                pass

        return contextlib.nullcontext(Bar())

    def warn(self, message):
        self.warnings.append(message)


@pytest.mark.slow
def test_left_out_views_are_placed_by_the_frozen_field_or_listed(project, tmp_path, monkeypatch):
    """transforms_unplaced.json with two views: a training image whose only guess is 1.5 degrees
    and 1.5 cm off, and an image of noise guessed at a training view's pose. The field places the
    first (its pixels land closer to the truth, and it scores as the known views do) and
    refuses the second, saying by how much its best fit fell short. The tiny field (15 dB) fits
    with the held-out views' gentler steps: at the placement's 1e-3 its weak gradient walks a
    view off, which the PSNR check then refuses."""
    from pipeline.formats.transforms import UNPLACED_FILE, read_transforms
    from pipeline.stages import train
    from pipeline.stages.train import PLACE_MARGIN_DB, _place_unplaced, _training_view_psnrs

    monkeypatch.setattr(train, "PLACE_STEPS", 200)
    monkeypatch.setattr(train, "PLACE_LR", 3e-4)

    views, box, field, cfg, trainer = _field_on_true_poses(project, refine_poses=True, pose_lr=1e-7,
                                                           hold_pose_frame=False)
    scene = project.root / "outputs" / "t" / "scene"
    cams, files, doc = read_transforms(scene / "transforms_train.json")
    noise = tmp_path / "noise.png"
    cv2.imwrite(str(noise), np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8))
    guess = _turned(views.c2w[2:3], 1.5, 0.015, seed=3)[0]
    frames = [{"file_path": str(files[2]), "transform_matrix": guess.tolist(), "reason": "1 board marker(s) found",
               "guesses": [guess.tolist()]},
              {"file_path": str(noise), "transform_matrix": cams[5].c2w.tolist(), "reason": "unreadable markers",
               "guesses": [cams[5].c2w.tolist()]}]
    data = tmp_path / "calibrate"
    data.mkdir()
    (data / UNPLACED_FILE).write_text(json.dumps({k: doc[k] for k in doc if k != "frames"} | {"frames": frames}))
    reference = _training_view_psnrs(trainer, views)
    ctx = _QuietContext()
    from pipeline.engine.artifacts import Input, outputs_of
    from pipeline.stages.train import _Dataset

    dataset = _Dataset(Input("calibrate", "calibrate", data, {}, outputs_of("pipeline.stages.calibrate")),
                       Input("scene", "scene", scene, {}, outputs_of("pipeline.stages.scene")))
    placed, record = _place_unplaced(ctx, trainer, dataset, "calibrate", box, reference, 1.0)
    assert record["given"] == 2 and record["placed"] == 1 and len(placed) == 1, (reference, {k: v for k, v in record["views"][0].items() if k != "file"})
    first, second = record["views"]
    assert first["placed"] and first["calibration"] == "1 board marker(s) found"
    assert first["psnr"] >= np.median(reference) - PLACE_MARGIN_DB
    assert not second["placed"] and "dB" in second["reason"] and second["psnr"] < 15
    assert len(ctx.warnings) == 1 and "noise.png" in ctx.warnings[0]
    camera, file_path, truth = placed[0]
    assert file_path == str(files[2]) and truth is not None  # found through the scene input
    before = _pixel_error(guess[None], views.c2w[2:3], views.intrinsics[2:3], box)
    after = _pixel_error(camera.c2w[None], views.c2w[2:3], views.intrinsics[2:3], box)
    assert before > 1.0 and after < 0.75 * before, (before, after)


@pytest.mark.slow
def test_refined_poses_are_written_and_scored(project):
    """With refine_poses the stage writes transforms.json of the refined training poses and
    scores them against the scene's truth; given true poses, refinement keeps them close."""
    project.stages(STAGES.replace("checkpoints = [50]", "checkpoints = []\nrefine_poses = true"))
    code, _, err = project.cli("run")
    assert code == 0, err
    assert "/train/world/refined_cameras/0000" in _rerun_entities(project)
    out = project.root / "outputs" / "t"
    refined = json.loads((out / "train" / "transforms.json").read_text())
    given = json.loads((out / "scene" / "transforms_train.json").read_text())
    assert [f["file_path"] for f in refined["frames"]] == [f["file_path"] for f in given["frames"]]
    assert refined["aabb"] == given["aabb"]
    scores = json.loads((out / "train" / "metrics.json").read_text())["pose_refinement"]
    assert scores["error_before"]["rotation_deg_median"] < 1e-3
    for key, moved in scores["moved"].items():  # true poses in: what they moved is their error
        assert scores["error_after"][key] == pytest.approx(moved, rel=1e-3, abs=1e-3)
    assert 0 < scores["moved"]["rotation_deg_median"] < 1.0 and scores["moved"]["translation_mm_max"] < 20
    # Given true poses, the similarity that best maps them onto the truth is none at all.
    assert scores["error_before_similarity"]["scale"] == pytest.approx(1.0, abs=1e-6)
    assert scores["error_before_similarity"]["translation_mm_median"] < 1e-3
    assert 0.9 < scores["error_after_similarity"]["scale"] < 1.1


def test_pose_refinement_with_view_ramp_is_refused(project):
    project.stages(STAGES.replace("checkpoints = [50]", "checkpoints = []\nrefine_poses = true\nview_ramp = 0.2"))
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 2 and "Traceback" not in err
    assert "refine_poses" in err and "view_ramp" in err
