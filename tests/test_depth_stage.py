"""The depth stage on a tiny trained NeRF: every method's files for the PhoXi camera, scored
against the scene's truth; a camera of the user's own without truth; bad settings refused; and
the error metrics on hand-made depth maps."""

import json

import cv2
import numpy as np
import pytest

STAGES = """
[pipeline]
name = "t"
device = "cpu"

[stages.scene]
kind = "scene"
objects = [{ shape = "tumbler" }]
layout = "singulated"
spp = 1
test_spp = 1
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
test_views = 1
checkpoints = [100]

[stages.depth]
kind = "depth"
inputs = ["train", "scene"]
"""

OWN_CAMERA = """
[stages.side]
kind = "depth"
inputs = ["train"]
checkpoint = 100
methods = ["threshold"]
[stages.side.camera]
width = 40
height = 30
fx = 40.0
fy = 40.0
cx = 20.0
cy = 15.0
eye = [0.3, 0.0, 0.3]
target = [0.0, 0.0, 0.02]
"""


@pytest.mark.slow
def test_depth_stage_writes_every_method_and_scores_it(project):
    project.stages(STAGES + OWN_CAMERA)
    code, _, err = project.cli("run")
    assert code == 0, err
    art = project.root / "outputs" / "t" / "depth"
    cam = json.loads((art / "camera.json").read_text())
    assert (cam["w"], cam["h"], cam["fl_x"]) == (516, 386, 552.5)
    truth = np.load(project.root / "outputs" / "t" / "scene" / "sensor" / "gt_depth.npy")
    for method in ("vanilla", "threshold", "median", "sensor", "truth"):
        depth = np.load(art / f"{method}.npy")
        assert depth.shape == (386, 516) and depth.dtype == np.float32
        mm = cv2.imread(str(art / f"{method}_mm.png"), cv2.IMREAD_UNCHANGED)
        assert mm.dtype == np.uint16
        valid = np.isfinite(depth)
        assert np.array_equal(mm > 0, valid)
        assert np.abs(mm[valid] / 1000.0 - depth[valid]).max() <= 0.0005 + 1e-6
        assert cv2.imread(str(art / f"{method}_color.png")).shape == (386, 516, 3)
        from pipeline.formats.depth_maps import read_ply_points

        points = read_ply_points(art / f"{method}.ply")
        assert len(points) == valid.sum()
    # the files hold what the renderer gives for that model and camera, method by method (the
    # depths themselves are tested on analytic fields in test_depth_render.py)
    from pipeline.cameras import Camera
    from pipeline.nerf.depth_renderer import DensityModel, DepthConfig, DepthRenderer

    direct = DepthRenderer(DensityModel.load(project.root / "outputs" / "t" / "train" / "model.npz"),
                           DepthConfig()).render(Camera.from_json(cam))
    for method in ("vanilla", "threshold", "median"):
        np.testing.assert_array_equal(np.load(art / f"{method}.npy"), direct[method])
    np.testing.assert_array_equal(np.load(art / "sensor.npy"),
                                  np.load(project.root / "outputs" / "t" / "scene" / "sensor" / "depth.npy"))
    np.testing.assert_array_equal(np.load(art / "truth.npy"), truth)
    assert np.isfinite(truth).mean() > 0.9
    metrics = json.loads((art / "metrics.json").read_text())
    assert metrics["ground_truth"] == "the scene's sensor view"
    assert set(metrics["methods"]) == {"vanilla", "threshold", "median", "sensor"}
    for m in metrics["methods"].values():
        assert m["pixels_transparent"] > 100
        assert 0 <= m["missing_fraction_transparent"] <= 1
    assert cv2.imread(str(art / "comparison.png")) is not None
    from rerun.chunk import RrdReader

    summary = RrdReader(project.root / "outputs" / "t.rrd").stream().collect().summary()
    entities = {line.split()[0] for line in summary.splitlines()}
    assert {"/depth/world/threshold", "/depth/world/threshold/depth", "/depth/world/threshold_points"} <= entities

    side = project.root / "outputs" / "t" / "side"
    assert np.load(side / "threshold.npy").shape == (30, 40)
    assert not (side / "vanilla.npy").exists()
    metrics = json.loads((side / "metrics.json").read_text())
    assert metrics["ground_truth"] is None and "mean_abs_error_mm_all" not in metrics["methods"]["threshold"]
    assert metrics["model"] == "checkpoints/model_00100.npz"


@pytest.mark.slow
def test_bad_depth_settings_are_refused_by_name(project):
    project.stages(STAGES.replace("iterations = 300", "iterations = 20"))
    assert project.cli("run", "--rerun", "off", "--until", "train")[0] == 0
    for extra, message in (('methods = ["expected"]', "[stages.depth] methods[0]:"),
                           ("step = 0.005", "[stages.depth] step: expected number in (0, 0.002]"),
                           ("threshold = -1.0", "[stages.depth] threshold: expected number > 0"),
                           ("checkpoint = 7", "input train has no checkpoints/model_00007.npz; its train stage "
                                              "saves it only if `checkpoints` lists that iteration")):
        project.stages(STAGES.replace("iterations = 300", "iterations = 20") + extra + "\n")
        code, _, err = project.cli("run", "--rerun", "off")
        assert code == 2 and "Traceback" not in err, err  # refused at load, or by the stage: bad input either way
        assert message in err, err
    project.stages(STAGES.replace("iterations = 300", "iterations = 20").replace('inputs = ["train", "scene"]',
                                                                                 'inputs = ["scene"]'))
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 2 and "[stages.depth] inputs: expected a train stage among the inputs; got scene (scene)" in err


def test_depth_errors_count_holes_see_through_and_false_surfaces():
    from pipeline.nerf.depth_errors import depth_errors

    first = np.full((2, 5), 0.5)
    opaque = first.copy()
    opaque[0] = 0.6  # row 0 is glass 10 cm in front of the table
    first[1, 4] = opaque[1, 4] = np.nan  # nothing there
    depth = np.array([[0.5, 0.6, np.nan, 0.45, 0.502], [0.5, 0.5, 0.5, 0.52, 0.3]])
    e = depth_errors(depth, first, opaque)
    assert e["pixels_transparent"] == 5 and e["pixels_all"] == 9
    assert e["hole_fraction_transparent"] == pytest.approx(0.2)
    assert e["see_through_fraction_transparent"] == pytest.approx(0.2)
    assert e["missing_fraction_transparent"] == pytest.approx(0.4)
    assert e["false_surface_fraction_transparent"] == pytest.approx(0.2)
    np.testing.assert_allclose(e["median_abs_error_mm_transparent"], 26.0)  # of 0, 2, 50, 100
    assert abs(e["see_through_fraction_all"] - 2 / 9) < 1e-12  # 0.6 on glass, 0.52 on the table


def test_the_colour_range_keeps_a_small_object_of_the_truth():
    from pipeline.stages.depth import _depth_range

    first = np.full((100, 100), 0.70, np.float32)
    first[50:55, 50:55] = 0.65  # 0.25 % of the pixels: a percentile range would lose it
    first[0, 0] = np.nan
    assert _depth_range({"threshold": first}, {"first": first}) == pytest.approx((0.65, 0.70))
    flat = np.full((4, 4), 0.7, np.float32)
    lo, hi = _depth_range({"threshold": flat}, {"first": flat})
    assert lo < 0.7 < hi
