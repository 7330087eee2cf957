"""The calibrate stage: poses from markers against ground truth, importers, round trips and
bad input."""

import json
import os
import shutil

import cv2
import numpy as np
import pytest

from conftest import run_cli
from pipeline.calibration.rigid import rotation_error_deg
from pipeline.cameras import Camera, look_at
from pipeline.formats import colmap
from pipeline.formats.transforms import read_transforms, write_transforms

SCENE = """
[pipeline]
name = "s"
device = "cpu"

[stages.scene]
kind = "scene"
spp = 4

[stages.scene.sensor]
enabled = false

[stages.scene.cameras]
width = 640
height = 480
elevations = [30.0, 55.0]
per_ring = [5, 5]
test_every = 5
"""


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The default glassware clutter on the board, 10 views at 640 x 480, rendered once."""
    root = tmp_path_factory.mktemp("scene")
    (root / "stages.toml").write_text(SCENE)
    code, _, err = run_cli(root, "run", "--rerun", "off")
    assert code == 0, err
    return (root / "outputs" / "s" / "scene").resolve()


def _calibrate(project, scene, **params):
    lines = ['[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.calibrate]\nkind = "calibrate"']
    params.setdefault("board", str(scene / "gt" / "board.json"))
    for key, value in params.items():
        lines.append(f"{key} = {json.dumps(value)}")
    project.stages("\n".join(lines) + "\n")
    code, out, err = project.cli("run", "--rerun", "off")
    art = project.root / "outputs" / "t" / "calibrate"
    return code, err, art


def _pose_errors(art, scene):
    cams, paths, _ = read_transforms(art / "transforms_train.json")
    test, tpaths, _ = read_transforms(art / "transforms_test.json")
    report = json.loads((art / "report.json").read_text())
    sources = {w["image"]: w["source"] for w in report["written"]}
    truth_cams, truth_paths, _ = read_transforms(scene / "gt" / "transforms.json")
    truth = {p.name: c for p, c in zip(truth_paths, truth_cams)}
    rot, trans = [], []
    for c, p in zip(cams + test, paths + tpaths):
        gt = truth[os.path.basename(sources[f"images/{p.name}"])]
        rot.append(rotation_error_deg(c.c2w[:3, :3], gt.c2w[:3, :3]))
        trans.append(1000 * np.linalg.norm(c.position - gt.position))
    return np.median(rot), np.median(trans), cams[0]


@pytest.mark.slow
def test_aruco_poses_match_ground_truth(project, scene):
    code, err, art = _calibrate(project, scene, images=str(scene / "images"), refine_focal=False, fx=scene_fx(scene))
    assert code == 0, err
    rot, trans, _ = _pose_errors(art, scene)
    assert rot < 0.1 and trans < 1.0, (rot, trans)
    report = json.loads((art / "report.json").read_text())
    assert report["overall_rms_px"] < 0.5 and len(report["views"]) == 10


def scene_fx(scene) -> float:
    return read_transforms(scene / "transforms.json")[0][0].fx


@pytest.mark.slow
def test_aruco_recovers_a_focal_length_3_percent_off(project, scene):
    code, err, art = _calibrate(project, scene, images=str(scene / "images"), fx=scene_fx(scene), focal_scale=1.03)
    assert code == 0, err
    rot, trans, cam = _pose_errors(art, scene)
    assert abs(cam.fx / scene_fx(scene) - 1) < 0.005 and abs(cam.fy / scene_fx(scene) - 1) < 0.005
    assert rot < 0.2 and trans < 2.0


@pytest.mark.slow
def test_calibrate_from_an_input_stage_reports_errors_against_truth(project, scene):
    project.stages(f'[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.calibrate]\nkind = "calibrate"\n'
                   f'dataset = "{scene}"\nmethod = "known"\n')
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    art = project.root / "outputs" / "t" / "calibrate"
    cams, paths, _ = read_transforms(art / "transforms.json")
    gt_cams, _, _ = read_transforms(scene / "transforms.json")
    assert all(np.array_equal(a.c2w, b.c2w) for a, b in zip(cams, gt_cams))
    assert os.stat(paths[0]).st_nlink >= 2  # hard-linked, not copied


@pytest.mark.slow
def test_bad_views_are_excluded_and_listed(project, scene):
    photos = project.root / "photos"
    photos.mkdir()
    for i in range(1, 6):
        shutil.copy(scene / "images" / f"{i:04d}.png", photos / f"{i:04d}.png")
    (photos / "0006.png").write_bytes(b"not a png")
    cv2.imwrite(str(photos / "0007.png"), np.full((480, 640, 3), 128, np.uint8))  # no markers
    cv2.imwrite(str(photos / "0008.png"), cv2.resize(cv2.imread(str(scene / "images" / "0001.png")), (320, 240)))
    code, err, art = _calibrate(project, scene, images=str(photos), fx=scene_fx(scene), min_views=4)
    assert code == 0, err
    assert "views not registered, the rest go on" in err and "0006.png (unreadable image)" in err
    report = {os.path.basename(v["file"]): v for v in json.loads((art / "report.json").read_text())["views"]}
    assert report["0006.png"]["reason"] == "unreadable image"
    assert "0 board marker(s) found, min_markers = 2" in report["0007.png"]["reason"]
    assert report["0008.png"]["reason"] == "image is 320x240, the others 640x480"
    good = [report[f"{i:04d}.png"] for i in range(1, 6)]
    used = [g for g in good if g["status"] == "used"]
    assert len(used) >= 4  # a good view may still lose markers to the glass in front of them
    assert all("marker" in g["reason"] for g in good if g["status"] != "used")
    assert len(read_transforms(art / "transforms.json")[0]) == len(used)


@pytest.mark.slow
def test_too_few_usable_views_fails_clearly(project, scene):
    photos = project.root / "photos"
    photos.mkdir()
    shutil.copy(scene / "images" / "0001.png", photos / "a.png")
    cv2.imwrite(str(photos / "b.png"), np.full((480, 640, 3), 255, np.uint8))
    code, err, _ = _calibrate(project, scene, images=str(photos), min_views=3)
    assert code == 2 and "Traceback" not in err
    assert "fewer than min_views = 3" in err and "0 board marker(s) found" in err


@pytest.mark.slow
def test_pose_that_is_not_rigid_is_a_one_line_error(project, scene):
    cams, paths, _ = read_transforms(scene / "transforms.json")
    bad = cams[2].c2w.copy()
    bad[:3, :3] *= 1.1  # scaled
    cams[2] = cams[2].with_pose(bad)
    write_transforms(project.root / "transforms.json", cams, [str(p) for p in paths])
    code, err, _ = _calibrate(project, scene, method="known", dataset=str(project.root / "transforms.json"))
    assert code == 2
    line = [l for l in err.splitlines() if "failed" in l][0]
    assert "frame 2" in line and "not orthonormal" in line and "Traceback" not in err


def test_transforms_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    cams = []
    for k in range(4):
        eye = rng.normal(size=3) + np.array([0, 0, 2])
        cams.append(Camera(64, 48, 50.0 + k, 51.5, 32.25, 23.75, look_at(eye, rng.normal(size=3) * 0.1)))
    write_transforms(tmp_path / "a.json", cams, [f"images/{k}.png" for k in range(4)], {"aabb_scale": 4})
    back, files, doc = read_transforms(tmp_path / "a.json")
    assert doc["aabb_scale"] == 4 and "fl_x" in doc["frames"][0]  # per-frame intrinsics kept per frame
    for a, b in zip(cams, back):
        assert (a.fx, a.fy, a.cx, a.cy, a.width, a.height) == (b.fx, b.fy, b.cx, b.cy, b.width, b.height)
        assert np.array_equal(a.c2w, b.c2w)
    write_transforms(tmp_path / "b.json", back, [f"images/{k}.png" for k in range(4)], {"aabb_scale": 4})
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()


@pytest.mark.slow
def test_transforms_import_with_camera_angle_only_and_no_extensions(project, scene):
    src = project.root / "blender"
    (src / "train").mkdir(parents=True)
    cams, paths, _ = read_transforms(scene / "transforms.json")
    frames = []
    for k, (c, p) in enumerate(zip(cams[:4], paths)):
        shutil.copy(p, src / "train" / f"r_{k}.png")
        frames.append({"file_path": f"./train/r_{k}", "transform_matrix": c.c2w.tolist()})
    fov = 2 * np.arctan(640 / (2 * cams[0].fx))
    (src / "transforms_train.json").write_text(json.dumps({"camera_angle_x": fov, "frames": frames, "w": 640, "h": 480}))
    code, err, art = _calibrate(project, scene, method="transforms", dataset=str(src), scale=2.0, min_views=4)
    assert code == 0, err
    got, _, _ = read_transforms(art / "transforms.json")
    assert len(got) == 4 and abs(got[0].fx - cams[0].fx) < 1e-6
    np.testing.assert_allclose(got[1].position, 2.0 * cams[1].position)


@pytest.mark.slow
def test_colmap_model_round_trips_to_the_same_poses(project, scene):
    cams, paths, _ = read_transforms(scene / "transforms.json")
    model = project.root / "sparse"
    cam = cams[0]
    images = []
    for k, (c, p) in enumerate(zip(cams, paths)):
        K, w2c = c.to_opencv()
        images.append(colmap.image_from_world_to_camera(k + 1, 1, p.name, w2c))
    colmap.write_model(model, [colmap.ColmapCamera(1, "PINHOLE", cam.width, cam.height, [cam.fx, cam.fy, cam.cx, cam.cy])],
                       images)
    code, err, art = _calibrate(project, scene, method="colmap", dataset=str(model), images=str(scene / "images"),
                                board="")
    assert code == 2 and "board" in err  # an empty path is refused before running
    lines = ['[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.calibrate]\nkind = "calibrate"\nmethod = "colmap"',
             f'dataset = "{model}"', f'images = "{scene / "images"}"']
    project.stages("\n".join(lines) + "\n")
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    got, _, _ = read_transforms(art / "transforms.json")
    for a, b in zip(got, cams):
        np.testing.assert_allclose(a.c2w, b.c2w, atol=1e-6)
        assert abs(a.fx - b.fx) < 1e-9 and abs(a.cx - b.cx) < 1e-9
    # With the board, the model is moved into the board's frame at metric scale.
    shrunk = [colmap.ColmapImage(im.id, im.qvec, im.tvec * 0.1, im.camera_id, im.name) for im in images]
    colmap.write_model(model, [colmap.ColmapCamera(1, "PINHOLE", cam.width, cam.height, [cam.fx, cam.fy, cam.cx, cam.cy])],
                       shrunk)
    project.stages("\n".join(lines + [f'board = "{scene / "gt" / "board.json"}"']) + "\n")
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    got, _, _ = read_transforms(art / "transforms.json")
    errors = [np.linalg.norm(a.position - b.position) for a, b in zip(got, cams)]
    assert np.median(errors) < 0.003
    assert abs(json.loads((art / "report.json").read_text())["scale"] - 10.0) < 0.05


def _board_view(scene):
    """(gray image, decoded markers, true world-to-camera, intrinsics) of the scene's view that
    decodes the most markers."""
    from pipeline.calibration.bundle import Intrinsics
    from pipeline.calibration.markers import BoardSpec, detect, make_detector

    board = BoardSpec.load(scene / "gt" / "board.json")
    detector = make_detector(board.dictionary)
    cams, paths, _ = read_transforms(scene / "gt" / "transforms.json")
    views = []
    for cam, path in zip(cams, paths):
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        views.append((detect(gray, board, detector).n_markers, gray, cam))
    n, gray, cam = max(views, key=lambda v: v[0])
    k, w2c = cam.to_opencv()
    assert n >= 3
    return board, gray, detect(gray, board, detector), w2c, Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2])


@pytest.mark.slow
def test_board_search_finds_the_markers_one_decoded_marker_leads_to(scene):
    from pipeline.calibration.board_search import pose_from_board
    from pipeline.calibration.markers import Detection

    board, gray, decoded, w2c, intr = _board_view(scene)
    one = Detection(decoded.image_points[:4], decoded.world_points[:4], decoded.marker_ids[:4])
    hit = pose_from_board(gray, one, board, intr, min_markers=2)
    assert hit is not None
    pose, found = hit
    assert found.n_markers >= decoded.n_markers - 1
    assert rotation_error_deg(pose[:3, :3], w2c[:3, :3]) < 0.5
    centre = lambda m: -m[:3, :3].T @ m[:3, 3]  # noqa: E731
    assert 1000 * np.linalg.norm(centre(pose) - centre(w2c)) < 5.0


@pytest.mark.slow
def test_board_search_refuses_a_marker_where_none_is(scene):
    """A marker 'decoded' on a blank image leads to markers whose bits are not there."""
    from pipeline.calibration.board_search import pose_from_board
    from pipeline.calibration.markers import Detection

    board, gray, decoded, _w2c, intr = _board_view(scene)
    blank = np.full_like(gray, 200)
    one = Detection(decoded.image_points[:4], decoded.world_points[:4], decoded.marker_ids[:4])
    assert pose_from_board(blank, one, board, intr, min_markers=2) is None
    # The same image with the markers' ids swapped: the bits disagree with every projection.
    swapped = Detection(decoded.image_points[:4], decoded.world_points[4:8], decoded.marker_ids[4:8])
    hit = pose_from_board(gray, swapped, board, intr, min_markers=2)
    assert hit is None

