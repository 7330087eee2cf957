"""Views placed by image features (pipeline/calibration/feature_registration.py), on photos of
a flat board with a speckled work area made by homography: poses known exactly, no renderer."""

import json
import os

import cv2
import numpy as np
import pytest

from conftest import run_cli
from pipeline.calibration.bundle import Intrinsics
from pipeline.calibration.rigid import rotation_error_deg
from pipeline.cameras import Camera, look_at
from pipeline.scenes.board import make_board

W, H, F = 320, 240, 300.0
K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])  # OpenCV: pixel centres at integers


def _w2c(azimuth_deg: float, elevation_deg: float = 45.0, distance: float = 0.62) -> np.ndarray:
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    eye = distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return Camera(W, H, F, F, W / 2, H / 2, look_at(eye, (0.0, 0.0, 0.0))).to_opencv()[1]


@pytest.fixture(scope="module")
def board_photos(tmp_path_factory):
    """12 views around the board, 30 degrees apart; returns (folder, board.json, {name: w2c})."""
    root = tmp_path_factory.mktemp("board_photos")
    board = make_board()
    tex = board.texture.copy()
    rows, cols = tex.shape[:2]
    ppm = cols / board.size[0]
    wx = board.origin[0] + (np.arange(cols) + 0.5) / ppm
    wy = board.origin[1] + (np.arange(rows) + 0.5) / ppm
    work = (np.abs(wy)[:, None] < 0.17) & (np.abs(wx)[None, :] < 0.17)
    rng = np.random.default_rng(0)
    speckle = cv2.GaussianBlur(rng.uniform(0, 1, (rows, cols)).astype(np.float32), (0, 0), 3.0)
    speckle = (speckle - speckle.min()) / (speckle.max() - speckle.min())
    tex[work] = (0.15 + 0.7 * speckle[work])[:, None]
    tex = cv2.GaussianBlur(tex, (0, 0), 1.2)  # against aliasing: the board is minified some 3x
    srgb = np.where(tex <= 0.0031308, 12.92 * tex, 1.055 * np.power(tex, 1 / 2.4) - 0.055)
    tex8 = np.round(np.clip(srgb, 0, 1) * 255).astype(np.uint8)
    texel_to_world = np.array([[1 / ppm, 0, board.origin[0] + 0.5 / ppm], [0, 1 / ppm, board.origin[1] + 0.5 / ppm],
                               [0, 0, 1.0]])
    poses = {}
    photos = root / "photos"
    photos.mkdir()
    for v in range(12):
        w2c = _w2c(30.0 * v + 5.0, 45.0 if v % 2 else 38.0)
        homography = K @ w2c[:3][:, [0, 1, 3]] @ texel_to_world
        image = cv2.warpPerspective(tex8, homography, (W, H), flags=cv2.INTER_LINEAR, borderValue=(90, 70, 50))
        name = f"{v:04d}.png"
        cv2.imwrite(str(photos / name), image)
        poses[name] = w2c
    (root / "board.json").write_text(json.dumps(board.to_json()))
    return photos, root / "board.json", poses


def test_a_view_is_placed_by_its_features_against_the_known_ones(board_photos):
    from pipeline.calibration import feature_registration as fr

    photos, _, poses = board_photos
    names = sorted(poses)
    feats = {n: fr.features(cv2.imread(str(photos / n), cv2.IMREAD_GRAYSCALE)) for n in names}
    intr = Intrinsics(F, F, K[0, 2], K[1, 2])
    for target in (names[3], names[8]):
        known = {k: (feats[n], poses[n]) for k, n in enumerate(names) if n != target}
        found = fr.register(feats[target], known, intr)
        assert found is not None and found.inliers >= 30
        assert rotation_error_deg(found.w2c[:3, :3], poses[target][:3, :3]) < 0.2
        centre = lambda m: -m[:3, :3].T @ m[:3, 3]  # noqa: E731
        assert 1000 * np.linalg.norm(centre(found.w2c) - centre(poses[target])) < 2.0


def test_featureless_views_are_not_placed(board_photos):
    """A uniform image and one of another board's speckle have nothing that triangulates."""
    from pipeline.calibration import feature_registration as fr

    photos, _, poses = board_photos
    names = sorted(poses)
    feats = {n: fr.features(cv2.imread(str(photos / n), cv2.IMREAD_GRAYSCALE)) for n in names}
    known = {k: (feats[n], poses[n]) for k, n in enumerate(names)}
    intr = Intrinsics(F, F, K[0, 2], K[1, 2])
    assert fr.register(fr.features(np.full((H, W), 128, np.uint8)), known, intr) is None
    other = cv2.GaussianBlur(np.random.default_rng(5).uniform(0, 255, (H, W)).astype(np.float32), (0, 0), 1.5)
    assert fr.register(fr.features(other.astype(np.uint8)), known, intr) is None


def test_the_calibrate_stage_places_a_view_whose_markers_are_covered(board_photos, tmp_path):
    """method aruco_features (the default): every marker of one photo painted over, the view is
    placed by its features; method aruco leaves it out, saying why."""
    photos, board_file, poses = board_photos
    covered = "0005.png"
    local = tmp_path / "photos"
    local.mkdir()
    board = json.loads(board_file.read_text())
    for name in poses:
        image = cv2.imread(str(photos / name))
        if name == covered:
            w2c = poses[name]
            for m in board["markers"]:
                corners = np.array(m["corners"])
                grown = corners.mean(0) + 1.4 * (corners - corners.mean(0))
                px = cv2.projectPoints(grown, cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3], K, None)[0].reshape(-1, 2)
                cv2.fillConvexPoly(image, np.round(px).astype(np.int32), (200, 200, 200))
        cv2.imwrite(str(local / name), image)
    for method in ("aruco", "aruco_features"):
        project = tmp_path / method
        project.mkdir()
        (project / "stages.toml").write_text(
            f'[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.calibrate]\nkind = "calibrate"\nmethod = "{method}"\n'
            f'images = "{local}"\nboard = "{board_file}"\nfx = {F}\nrefine_focal = false\nmin_views = 6\n')
        code, _, err = run_cli(project, "run", "--rerun", "off")
        assert code == 0, err
        art = project / "outputs" / "t" / "calibrate"
        report = json.loads((art / "report.json").read_text())
        view = {os.path.basename(v["file"]): v for v in report["views"]}[covered]
        assert view["markers"] == 0
        if method == "aruco":
            assert view["status"] == "rejected" and "0 board marker(s) found" in view["reason"]
            assert f"{covered} (0 board marker(s) found" in err
    assert view["status"] == "used" and view["registered_by"] == "features", view
    written = {os.path.basename(w["source"]): w["image"] for w in report["written"]}
    from pipeline.formats.transforms import read_transforms

    cams, files, _ = read_transforms(art / "transforms.json")
    cam = {f.name: c for c, f in zip(cams, files)}[os.path.basename(written[covered])]
    truth = Camera.from_opencv(W, H, K, poses[covered])
    assert rotation_error_deg(cam.c2w[:3, :3], truth.c2w[:3, :3]) < 0.3
    assert 1000 * np.linalg.norm(cam.position - truth.position) < 3.0
