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


@pytest.mark.slow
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


@pytest.mark.slow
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


def _cover_markers(image: np.ndarray, board: dict, w2c: np.ndarray) -> None:
    """Paint every board marker (grown by 40 %) over in the photo taken from w2c."""
    for m in board["markers"]:
        corners = np.array(m["corners"])
        grown = corners.mean(0) + 1.4 * (corners - corners.mean(0))
        px = cv2.projectPoints(grown, cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3], K, None)[0].reshape(-1, 2)
        cv2.fillConvexPoly(image, np.round(px).astype(np.int32), (200, 200, 200))


def _photos_with_covered_markers(board_photos, folder, covered) -> None:
    """The board photos copied into `folder`, those named in `covered` with their markers painted over."""
    photos, board_file, poses = board_photos
    folder.mkdir()
    board = json.loads(board_file.read_text())
    for name in poses:
        image = cv2.imread(str(photos / name))
        if name in covered:
            _cover_markers(image, board, poses[name])
        cv2.imwrite(str(folder / name), image)


def _calibrated(tmp_path, method: str, images, board_file, min_views: int):
    """The calibrate stage run with `method` on `images`: (exit code, stdout, stderr), its folder."""
    project = tmp_path / method
    project.mkdir()
    (project / "stages.toml").write_text(
        f'[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.calibrate]\nkind = "calibrate"\nmethod = "{method}"\n'
        f'images = "{images}"\nboard = "{board_file}"\nfx = {F}\nrefine_focal = false\nmin_views = {min_views}\n')
    return run_cli(project, "run", "--rerun", "off"), project / "outputs" / "t" / "calibrate"


@pytest.mark.slow
def test_the_calibrate_stage_places_a_view_whose_markers_are_covered(board_photos, tmp_path):
    """method aruco_features (the default): every marker of one photo painted over, the view is
    placed by its features; method aruco leaves it out, saying why."""
    _, board_file, poses = board_photos
    covered = "0005.png"
    local = tmp_path / "photos"
    _photos_with_covered_markers(board_photos, local, [covered])
    for method in ("aruco", "aruco_features"):
        (code, _, err), art = _calibrated(tmp_path, method, local, board_file, 6)
        assert code == 0, err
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


@pytest.mark.slow
def test_views_placed_by_features_count_towards_min_views(board_photos, tmp_path):
    """Seven of the twelve photos with every marker painted over, min_views = 7: aruco stops with
    one line (5 views); aruco_features starts from those 5 and places the rest by their
    features, each view it places joining the known ones (all 12 here; from the 5 alone, 6)."""
    board_file = board_photos[1]
    local = tmp_path / "photos"
    _photos_with_covered_markers(board_photos, local, [f"{v:04d}.png" for v in range(5, 12)])
    results = {method: _calibrated(tmp_path, method, local, board_file, 7) for method in ("aruco", "aruco_features")}
    (code, _, err), _ = results["aruco"]
    assert code != 0 and "5 view(s) with enough markers, fewer than min_views = 7" in err
    (code, _, err), art = results["aruco_features"]
    assert code == 0, err
    report = json.loads((art / "report.json").read_text())
    placed = [v for v in report["views"] if v["status"] == "used"]
    assert len(placed) >= 10, \
        [(os.path.basename(v["file"]), v.get("reason")) for v in report["views"]]


@pytest.mark.slow
def test_a_view_left_out_is_handed_on_with_first_guesses_of_its_pose(board_photos, tmp_path):
    """One photo with all but one marker painted over and its work area blanked: neither the
    board nor its features place it, so calibrate leaves it out and hands it on in
    transforms_unplaced.json, with its reason and first guesses (the one marker's planar-PnP
    solutions), one of them near the truth, for the train stage to place."""
    from pipeline.formats.transforms import UNPLACED_FILE, read_transforms

    photos, board_file, poses = board_photos
    name = "0004.png"
    local = tmp_path / "photos"
    _photos_with_covered_markers(board_photos, local, [])
    board = json.loads(board_file.read_text())
    image = cv2.imread(str(local / name))
    w2c = poses[name]
    visible = []
    for m in board["markers"]:
        px = cv2.projectPoints(np.array(m["corners"]), cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3], K, None)[0]
        if np.all((px[..., 0] > 5) & (px[..., 0] < W - 5) & (px[..., 1] > 5) & (px[..., 1] < H - 5)):
            visible.append(m)
    keep = max(visible, key=lambda m: -np.linalg.norm(np.mean(m["corners"], 0)))  # the nearest the centre
    _cover_markers(image, {"markers": [m for m in board["markers"] if m is not keep]}, w2c)
    work = np.array([[-0.18, -0.18, 0], [0.18, -0.18, 0], [0.18, 0.18, 0], [-0.18, 0.18, 0]], float)
    px = cv2.projectPoints(work, cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3], K, None)[0].reshape(-1, 2)
    cv2.fillConvexPoly(image, np.round(px).astype(np.int32), (200, 200, 200))
    cv2.imwrite(str(local / name), image)
    (code, _, err), art = _calibrated(tmp_path, "aruco_features", local, board_file, 6)
    assert code == 0, err
    report = json.loads((art / "report.json").read_text())
    view = {os.path.basename(v["file"]): v for v in report["views"]}[name]
    assert view["status"] == "rejected" and view["guesses"] >= 1, view
    cams, files, doc = read_transforms(art / UNPLACED_FILE)
    assert len(cams) == 1 and files[0].is_file()
    assert files[0].read_bytes() == (local / name).read_bytes()
    frame = doc["frames"][0]
    assert "min_markers" in frame["reason"] and len(frame["guesses"]) == view["guesses"]
    truth = Camera.from_opencv(W, H, K, w2c)
    errors = [rotation_error_deg(np.array(g)[:3, :3], truth.c2w[:3, :3]) for g in frame["guesses"]]
    assert min(errors) < 2.0, errors
    written = {os.path.basename(w["source"]) for w in report["written"]}
    assert name in written  # the report maps its image back to the photo, as for the placed views
    metrics = json.loads((art / "metrics.json").read_text())
    assert metrics["rejected"] == 1 and metrics["rejected_with_guesses"] == 1
