"""The data a stage is given is checked: bad poses, depths, images and splits fail in one line
that names the user's file (and the frame or the pixels), without a traceback; a dataset
without test views trains; and train's wall-clock numbers stay out of its artifact, so that a
retrained model of the same bytes leaves what follows fresh."""

import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.cameras import Camera, look_at
from pipeline.engine.errors import UserError
from pipeline.formats.transforms import read_transforms, write_transforms

BOX = [[-0.2, -0.2, -0.01], [0.2, 0.2, 0.2]]

FILES_KIND = '''
"""Test kind: copies the folder `source` into its artifact, as a user's own stage kind would
write a dataset (no checks of its own), and declares its views."""
import shutil
from dataclasses import dataclass

from pipeline.engine.artifacts import Artifact, Outputs


@dataclass
class Params:
    source: str = ""
    """The folder to copy."""


OUTPUTS = Outputs(train_views=Artifact("transforms_train.json", "the training views", optional=True),
                  test_views=Artifact("transforms_test.json", "the held-out views", optional=True))


def run(ctx, p):
    shutil.copytree(p.source, ctx.out, dirs_exist_ok=True)
'''

TINY_TRAIN = """
iterations = 20
target_samples = 4096
levels = 2
log2_table = 10
max_resolution = 32
hidden = 16
occupancy_cell = 0.02
occupancy_warmup = 8
"""


def _dataset(folder: Path, n: int = 5, box=BOX, name: str = "transforms_train.json") -> tuple[list, list[str]]:
    """n views of 64 x 48 noise around the origin, written as a transforms file in `folder`."""
    rng = np.random.default_rng(0)
    cams = []
    for k in range(n):
        a = 2 * math.pi * k / n
        cams.append(Camera(64, 48, 60.0, 60.0, 32.0, 24.0,
                           look_at((0.5 * math.cos(a), 0.5 * math.sin(a), 0.35), (0.0, 0.0, 0.03))))
    names = [f"images/{k:04d}.png" for k in range(n)]
    (folder / "images").mkdir(parents=True, exist_ok=True)
    for f in names:
        cv2.imwrite(str(folder / f), rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    write_transforms(folder / name, cams, names, {"aabb": box} if box is not None else {})
    return cams, names


PROGRESS = ("[", "  ", "pybullet build time", "Warp ")
"""How the lines of a run's progress start (stage started and finished, inner loops, the
libraries' banners); the rest is the failure's report."""


def _failure(err: str, stage: str) -> str:
    """The engine's one line for a failed stage; checks that nothing else said more: besides
    the progress, at most 3 lines (the error and the run's summary)."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if f"stage {stage} failed: " in line]
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    assert len([line for line in err.splitlines() if not line.startswith(PROGRESS)]) <= 3, err
    return lines[0][lines[0].index(f"stage {stage} failed: "):]


# -- 1. the train stage checks the poses and intrinsics itself -----------------------------------

def _bad_camera(kind: str, cam: Camera) -> Camera:
    c2w = cam.c2w.copy()
    fx, w = cam.fx, cam.width
    if kind == "nan":
        c2w[0, 1] = np.nan
    elif kind == "scaled":
        c2w[:3, :3] *= 1.1
    elif kind == "reflection":
        c2w[:3, 0] *= -1
    elif kind == "last_row":
        c2w[3] = [0.0, 0.0, 0.5, 1.0]
    elif kind == "far":
        c2w[:3, 3] = [1e4, 0.0, 0.0]  # 10 km from a 0.5 m box: another unit
    elif kind == "flipped":  # turned half round its x axis: looking up, away from the table
        c2w[:3, 1:3] *= -1
    elif kind == "thousand":  # the position in millimetres, the box in metres
        c2w[:3, 3] *= 1000
    elif kind == "hundreds":  # not far enough to be 1000 box sizes away, but the box a speck
        c2w[:3, 3] *= 300
    elif kind == "focal":
        fx = -60.0
    elif kind == "size":
        w = 0
    return Camera(w, cam.height, fx, cam.fy, cam.cx, cam.cy, c2w)


@pytest.mark.parametrize("kind, words", [
    ("nan", "transform_matrix holds NaN or infinite entries"),
    ("scaled", "rotation is not orthonormal (R^T R off by 0.21"),
    ("reflection", "rotation is a reflection (determinant -1)"),
    ("last_row", "last row is [0.0, 0.0, 0.5, 1.0]; expected [0, 0, 0, 1]"),
    ("far", "from the scene box (aabb), more than 1000 x its size"),
    ("flipped", "the scene box (aabb) lies wholly behind the camera: a flipped pose"),
    ("thousand", "more than 1000 x its size 0.603: wrong units?"),
    ("hundreds", "px of the camera's 64 x 48 image: poses in other units than the box?"),
    ("focal", "fl_x = -60.0; expected a positive focal length"),
    ("size", "image size w = 0, h = 48"),
])
def test_train_refuses_a_bad_camera_naming_the_file_and_frame(tmp_path, kind, words):
    from pipeline.stages.train import _load_views

    cams, names = _dataset(tmp_path)
    cams[3] = _bad_camera(kind, cams[3])
    write_transforms(tmp_path / "transforms_train.json", cams, names, {"aabb": BOX})
    with pytest.raises(UserError) as e:
        _load_views(tmp_path / "transforms_train.json", "transforms_train.json (from stage data)")
    message = str(e.value)
    assert "\n" not in message
    assert message.startswith("train: transforms_train.json (from stage data): frame 3 (images/0003.png): "), message
    assert words in message, message


def test_real_poses_written_with_six_decimals_pass(tmp_path):
    from pipeline.stages.train import _load_views

    cams, names = _dataset(tmp_path)
    doc = json.loads((tmp_path / "transforms_train.json").read_text())
    for f in doc["frames"]:
        f["transform_matrix"] = np.round(np.array(f["transform_matrix"]), 6).tolist()
    (tmp_path / "transforms_train.json").write_text(json.dumps(doc))
    views, _, got = _load_views(tmp_path / "transforms_train.json")
    assert views.images.shape == (5, 48, 64, 3) and len(got) == 5


def test_a_bad_pose_from_a_users_own_kind_stops_train_in_one_line(project):
    """A stage kind that writes poses without checking them: train refuses the non-rigid one
    before training, names the frame, and caches nothing."""
    project.write("kinds/files.py", FILES_KIND)
    src = project.root / "user_data"
    cams, names = _dataset(src)
    cams[1] = _bad_camera("scaled", cams[1])
    write_transforms(src / "transforms_train.json", cams, names, {"aabb": BOX})
    project.stages(f'[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.data]\nkind = "kinds.files"\n'
                   f'source = "{src}"\n[stages.train]\nkind = "train"\ninputs = ["data"]\n' + TINY_TRAIN)
    code, _, err = project.cli("run", "--rerun", "off")
    line = _failure(err, "train")
    assert code == 2
    assert ("train: transforms_train.json (from stage data): frame 1 (images/0001.png): transform_matrix rotation "
            "is not orthonormal") in line
    assert not (project.root / "outputs" / "t" / "train").exists()


# -- 2. the grasp stage checks its depth image -----------------------------------------------------

DEPTHS_KIND = '''
"""Test kind: a 64 x 48 camera looking down from 0.7 m and depth images of it, good and bad."""
import json
from dataclasses import dataclass

import numpy as np

from pipeline.cameras import Camera, look_at


@dataclass
class Params:
    seed: int = 0
    """Unused."""


def run(ctx, p):
    cam = Camera(64, 48, 60.0, 60.0, 32.0, 24.0, look_at((0.0, 0.0, 0.7), (0.0, 0.0, 0.0)))
    (ctx.out / "camera.json").write_text(json.dumps(cam.to_json()))
    good = np.full((48, 64), 0.7, np.float32)
    inf = good.copy()
    inf[3, 4] = np.inf
    half = good.copy()
    half[:, :32] = -0.25
    for name, d in {"negative": np.full((48, 64), -1.0, np.float32), "infinite": inf, "half_negative": half,
                    "nan": np.full((48, 64), np.nan, np.float32), "zero": np.zeros((48, 64), np.float32),
                    "three_d": good[..., None], "ints": good.astype(np.int32),
                    "small": good[:24, :32]}.items():
        np.save(ctx.out / f"{name}.npy", d)
'''


@pytest.mark.parametrize("name, words", [
    ("negative", "3072 of 3072 pixels are negative (down to -1)"),
    ("half_negative", "1536 of 3072 pixels are negative (down to -0.25)"),
    ("infinite", "1 of 3072 pixels are infinite"),
    ("nan", "holds no valid depth (every pixel NaN or 0)"),
    ("zero", "holds no valid depth (every pixel NaN or 0)"),
    ("three_d", "is a 3-D array of shape [48, 64, 1]; expected a 2-D (h, w) image"),
    ("ints", "holds int32 values; expected float metres"),
    ("small", "is 32 x 24 (shape [24, 32]), but its camera camera.json (from stage depths) is 64 x 48"),
])
def test_a_bad_grasp_depth_is_one_line_naming_the_file(project, name, words):
    """A depth of all -1 once ended in a 22-line traceback from inpaint_depth."""
    project.write("kinds/depths.py", DEPTHS_KIND)
    project.stages(f'[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.depths]\nkind = "kinds.depths"\n'
                   f'[stages.grasp]\nkind = "grasp"\ninputs = ["depths"]\ndepth = "{name}.npy"\n'
                   'camera = "camera.json"\npolicy = "rank"\ncandidates = 10\n')
    code, _, err = project.cli("run", "--rerun", "off")
    line = _failure(err, "grasp")
    assert code == 2
    assert f"grasp: depth {name}.npy (from stage depths)" in line and words in line, line
    assert "objects/" not in line


def test_grasp_takes_zero_depth_for_a_hole():
    from pipeline.stages.grasp import _checked_depth

    cam = Camera(4, 3, 3.0, 3.0, 2.0, 1.5, np.eye(4))
    depth = np.full((3, 4), 0.5, np.float32)
    depth[0, 0], depth[1, 1] = 0.0, np.nan
    got = _checked_depth(depth, "d.npy", cam, "camera.json")
    assert np.isnan(got[0, 0]) and np.isnan(got[1, 1]) and np.isfinite(got).sum() == 10
    assert depth[0, 0] == 0.0  # the caller's array is left alone


# -- 3. calibrating only bad images names the files -------------------------------------------------

def _board(path: Path) -> Path:
    from pipeline.scenes.board import make_board

    path.write_text(json.dumps(make_board().to_json()))
    return path


def _calibrate_stages(project, **params) -> str:
    lines = ['[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.calibrate]\nkind = "calibrate"']
    lines += [f"{k} = {json.dumps(v)}" for k, v in params.items()]
    return project.stages("\n".join(lines) + "\n")


def test_calibrating_only_bad_images_names_the_files(project):
    photos = project.root / "photos"
    photos.mkdir()
    for k in range(2):
        (photos / f"{k:04d}.png").write_bytes(b"not a png")
    for k in range(2, 6):
        cv2.imwrite(str(photos / f"{k:04d}.png"), np.full((48, 64, 3), 128, np.uint8))  # no marker
    board = _board(project.root / "board.json")
    _calibrate_stages(project, images=str(photos), board=str(board), min_views=1)
    code, _, err = project.cli("run", "--rerun", "off")
    line = _failure(err, "calibrate")
    assert code == 2
    assert (f"0 view(s) with enough markers, fewer than min_views = 1: in {photos}: 0000.png (unreadable image), "
            "0001.png (unreadable image), 0002.png (0 board marker(s) found, min_markers = 2), "
            "... (6 files rejected)") in line, line

    # None readable: the same list, not just "none could be read".
    for k in range(2, 6):
        (photos / f"{k:04d}.png").unlink()
    _calibrate_stages(project, images=str(photos), board=str(board), min_views=1)
    code, _, err = project.cli("run", "--rerun", "off")
    line = _failure(err, "calibrate")
    assert f"none of the images could be read: in {photos}: 0000.png (unreadable image), 0001.png" in line, line


# -- 4. a missing image is named as the user wrote it -----------------------------------------------

@pytest.mark.parametrize("as_folder", [False, True])
def test_calibrate_import_names_a_missing_image_as_the_transforms_file_writes_it(project, as_folder):
    data = project.root / "user_data"
    _dataset(data, name="transforms_train.json" if as_folder else "transforms.json")
    (data / "images" / "0002.png").unlink()
    file = data / ("transforms_train.json" if as_folder else "transforms.json")
    _calibrate_stages(project, method="known", dataset=str(data if as_folder else file), min_views=1)
    code, _, err = project.cli("run", "--rerun", "off")
    line = _failure(err, "calibrate")
    assert code == 2
    assert f"calibrate: {file}: frame 2 (images/0002.png): image not found" in line, line
    assert not (project.root / "outputs" / "t" / "calibrate").exists()


def test_train_names_a_missing_image_by_its_frame_and_input_stage(project):
    project.write("kinds/files.py", FILES_KIND)
    src = project.root / "user_data"
    _dataset(src)
    (src / "images" / "0004.png").unlink()
    project.stages(f'[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.data]\nkind = "kinds.files"\n'
                   f'source = "{src}"\n[stages.train]\nkind = "train"\ninputs = ["data"]\n' + TINY_TRAIN)
    code, _, err = project.cli("run", "--rerun", "off")
    line = _failure(err, "train")
    assert code == 2
    assert "train: transforms_train.json (from stage data): frame 4 (images/0004.png): image not found" in line
    assert "objects/" not in line


# -- 6. calibrate keeps the scene box of a dataset ---------------------------------------------------

@pytest.mark.parametrize("method, scale, as_folder", [("known", 1.0, False), ("transforms", 2.0, False),
                                                      ("transforms", 2.0, True)])
def test_calibrate_keeps_the_scene_box_of_a_transforms_file(project, method, scale, as_folder):
    data = project.root / "user_data"
    _dataset(data, name="transforms_train.json" if as_folder else "transforms.json")
    dataset = data if as_folder else data / "transforms.json"
    _calibrate_stages(project, method=method, dataset=str(dataset), scale=scale, min_views=1)
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    art = project.root / "outputs" / "t" / "calibrate"
    for name in ("transforms.json", "transforms_train.json", "transforms_test.json"):
        box = json.loads((art / name).read_text())["aabb"]
        np.testing.assert_allclose(box, scale * np.array(BOX))  # in the units of the scaled poses
    cams, _, _ = read_transforms(art / "transforms_train.json")
    np.testing.assert_allclose(np.linalg.norm(cams[0].position[:2]), scale * 0.5)


def test_a_dataset_without_a_box_is_refused_by_train_saying_how_to_give_one(project):
    data = project.root / "user_data"
    _dataset(data, box=None, name="transforms.json")
    project.stages(f'[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.data]\nkind = "calibrate"\n'
                   f'method = "known"\ndataset = "{data / "transforms.json"}"\nmin_views = 1\n'
                   '[stages.train]\nkind = "train"\ninputs = ["data"]\n' + TINY_TRAIN)
    code, _, err = project.cli("run", "--rerun", "off")
    line = _failure(err, "train")
    assert code == 2
    assert "transforms_train.json (from stage data) has no usable 'aabb' (the scene box): add \"aabb\"" in line


# -- 5. a dataset without test views trains, and the report says so ---------------------------------

NO_TEST_SPLIT = """
[pipeline]
name = "t"
device = "cpu"

[stages.scene]
kind = "scene"
objects = [{ shape = "tumbler" }]
layout = "singulated"
spp = 1
test_spp = 1
[stages.scene.sensor]
enabled = false
[stages.scene.cameras]
width = 64
height = 48
elevations = [40.0]
per_ring = [6]
test_every = 0

[stages.cal]
kind = "calibrate"
method = "known"
inputs = ["scene"]
min_views = 1

[stages.report]
kind = "report"
inputs = ["scene", "train", "train_cal"]

[stages.train]
kind = "train"
inputs = ["scene"]
""" + TINY_TRAIN + """
[stages.train_cal]
kind = "train"
inputs = ["cal"]
""" + TINY_TRAIN


@pytest.mark.slow
def test_a_dataset_without_test_views_trains_and_the_report_says_no_held_out_views(project):
    """The scene's `cameras.test_every = 0` is "no test split", and so is a calibrate stage's
    import of it: both train, with no held-out scores, and the report says why."""
    project.stages(NO_TEST_SPLIT)
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    out = project.root / "outputs" / "t"
    assert read_transforms(out / "cal" / "transforms_test.json")[0] == []
    for train in ("train", "train_cal"):
        metrics = json.loads((out / train / "metrics.json").read_text())
        assert metrics["test_views"] == 0 and "psnr_test" not in metrics and "ssim_test" not in metrics
        assert (out / train / "model.npz").is_file() and not (out / train / "test").exists()
    text = (out / "report" / "report.md").read_text()
    assert "| held-out PSNR | no held-out views |" in text
    assert "| train | no held-out views | no held-out views |" in text  # the grid of the two NeRFs
    training_time = next(line for line in text.splitlines() if line.startswith("| training time |"))
    assert training_time.endswith(" s |"), training_time  # from the manifest's timings


# -- 7. train's timings stay out of its artifact: early cutoff works ---------------------------------

def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != ".pipeline.json"}


@pytest.mark.slow
def test_a_retrained_model_of_the_same_bytes_leaves_depth_fresh(project):
    """CPU training is deterministic: trained again (a parameter that changes the key but not
    the model), train writes the same bytes, and depth is cut off instead of rerun."""
    project.write("kinds/files.py", FILES_KIND)
    src = project.root / "user_data"
    _dataset(src)
    stages = (f'[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.data]\nkind = "kinds.files"\nsource = "{src}"\n'
              '[stages.train]\nkind = "train"\ninputs = ["data"]\npreview_every = 100\n' + TINY_TRAIN + """
[stages.depth]
kind = "depth"
inputs = ["train"]
methods = ["threshold"]
[stages.depth.camera]
width = 16
height = 12
fx = 16.0
fy = 16.0
cx = 8.0
cy = 6.0
eye = [0.3, 0.0, 0.3]
target = [0.0, 0.0, 0.02]
""")
    project.stages(stages)
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    out = project.root / "outputs" / "t"
    first = (out / "train").resolve()
    metrics = json.loads((first / "metrics.json").read_text())
    assert not any("second" in k for k in metrics), metrics
    timings = json.loads((first / ".pipeline.json").read_text())["timings"]
    assert {"training", "setup and compile"} <= set(timings)  # seconds only: `show` prints each in s

    project.edit("stages.toml", "preview_every = 100", "preview_every = 50")  # Rerun is off: no preview
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    second = (out / "train").resolve()
    assert second != first and _files(second) == _files(first)
    assert "depth fresh: its inputs' outputs did not change" in err and "cut off early" in err, err


def test_calibrate_names_an_upstream_stages_file_not_its_cache_folder(project):
    """Poses taken from an input stage (a user's own kind here): a missing image or a bad pose
    is named by the stage's file and frame, not by its place under objects/."""
    project.write("kinds/files.py", FILES_KIND)
    src = project.root / "user_data"
    _dataset(src)
    (src / "images" / "0002.png").unlink()
    project.stages(f'[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.data]\nkind = "kinds.files"\n'
                   f'source = "{src}"\n[stages.calibrate]\nkind = "calibrate"\nmethod = "known"\n'
                   'inputs = ["data"]\nmin_views = 1\n')
    code, _, err = project.cli("run", "--rerun", "off")
    line = _failure(err, "calibrate")
    assert code == 2
    assert ("calibrate: transforms_train.json (from stage data): frame 2 (images/0002.png): image not found"
            in line), line
    assert "objects/" not in line
