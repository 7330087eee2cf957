"""The grasp stage end to end on the ground-truth depth of a singulated glass bottle from the
scene stage, and its refusals of bad input."""

import json

import numpy as np
import trimesh
from bottle_scene import BOTTLE_SCENE
from scipy.spatial import cKDTree

STAGES = BOTTLE_SCENE + """
[stages.grasp]
kind = "grasp"
inputs = ["scene"]
policy = "rank"
candidates = 400
"""


def _mesh_in_world(scene_dir):
    obj = json.loads((scene_dir / "gt" / "scene.json").read_text())["objects"][0]
    mesh = trimesh.load(scene_dir / "gt" / obj["mesh"], force="mesh")
    mesh.apply_transform(np.array(obj["pose"]))
    return mesh


def test_best_grasp_on_true_depth_holds_the_bottle(project):
    project.stages(STAGES)
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    out = project.root / "outputs" / "t"
    doc = json.loads((out / "grasp" / "grasps.json").read_text())
    grasps = doc["grasps"]
    assert grasps and grasps[0]["collision_free"]
    # Ranked: collision-free first, then quality.
    free = [g["collision_free"] for g in grasps]
    assert free == sorted(free, reverse=True)
    best = grasps[0]
    assert {"centre", "closing_axis", "approach", "width", "quality", "image", "metrics"} <= set(best)
    assert best["width"] <= 0.05 and best["metrics"]["robust_ferrari_canny"] > 0
    # Its contacts lie on the bottle (the mesh sampled densely: 0.3 mm spacing).
    points, _ = trimesh.sample.sample_surface(_mesh_in_world(out / "scene"), 300_000, seed=0)
    dist, _ = cKDTree(points).query(np.array(best["contacts"]))
    assert (dist < 0.003).all(), dist
    metrics = json.loads((out / "grasp" / "metrics.json").read_text())
    assert metrics["candidates"] == len(grasps) and metrics["collision_free"] >= 1

    # The structured-light sensor sees through the glass to the table: nothing to grasp, and
    # the stage says so instead of failing.
    project.stages(STAGES.replace('candidates = 400', 'candidates = 400\ndepth = "sensor"'))
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    sensor = json.loads((out / "grasp" / "metrics.json").read_text())
    assert sensor["collision_free"] < metrics["collision_free"]


def test_bad_depth_input_is_refused_with_its_name(project):
    # A depth image the input does not declare: refused when the stages file loads.
    for value in ("nothing", "sensor/depth.npy", "sensor_camera"):
        project.stages(STAGES.replace('candidates = 400', f'depth = "{value}"'))
        code, _, err = project.cli("status")
        assert code == 2 and f"[stages.grasp] depth: expected one of the depth images scene (scene) declares: " \
            f"sensor, truth, truth_opaque; got {value!r}" in err, err
    # A camera file that is missing or not a camera: named, no traceback.
    for key, value, words in (("camera", "sensor/nothing.json", "not found"),
                              ("camera", "sensor/depth.npy", "is not a camera file")):
        project.stages(STAGES.replace('candidates = 400', f'{key} = "{value}"'))
        code, _, err = project.cli("run", "--rerun", "off")
        assert code != 0 and value.split("/")[-1] in err and words in err and "Traceback" not in err, err


def test_cross_entropy_policy_plans_on_the_same_depth(project):
    project.stages(STAGES.replace('policy = "rank"', 'policy = "cem"'))
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    out = project.root / "outputs" / "t"
    grasps = json.loads((out / "grasp" / "grasps.json").read_text())["grasps"]
    assert 0 < len(grasps) <= 512 + 3 * 64 and grasps[0]["collision_free"] and grasps[0]["quality"] > 0.9
    points, _ = trimesh.sample.sample_surface(_mesh_in_world(out / "scene"), 300_000, seed=0)
    dist, _ = cKDTree(points).query(np.array(grasps[0]["contacts"]))
    assert (dist < 0.003).all(), dist


def test_a_mask_keeps_grasps_on_its_object(project):
    import cv2

    project.stages(STAGES)
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    out = project.root / "outputs" / "t"

    def centres():
        grasps = json.loads((out / "grasp" / "grasps.json").read_text())["grasps"]
        assert grasps
        return np.array([[g["image"]["u"], g["image"]["v"]] for g in grasps])

    camera = json.loads((out / "scene" / "sensor" / "camera.json").read_text())
    split = camera["cx"]
    assert (centres()[:, 0] > split + 5).any()  # unmasked, grasps on both halves of the bottle
    # The object's mask cut to the half of the image left of the bottle's axis.
    mask = cv2.imread(str(out / "scene" / "sensor" / "mask.png"), cv2.IMREAD_UNCHANGED) > 0
    mask[:, int(split):] = False
    cv2.imwrite(str(project.root / "half.png"), mask.astype(np.uint8) * 255)
    project.stages(STAGES.replace('candidates = 400', f'candidates = 400\nmask = "{project.root / "half.png"}"'))
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    assert (centres()[:, 0] < split + 5).all()
