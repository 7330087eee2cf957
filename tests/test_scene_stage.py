"""The scene stage end to end on a tiny scene: dataset, ground truth, sensor, determinism."""

import json

import cv2
import numpy as np
import pytest
import trimesh

from pipeline.formats.transforms import read_transforms

STAGES = """
[pipeline]
name = "t"
device = "cpu"
seed = {seed}

[stages.scene]
kind = "scene"
layout = "singulated"
objects = [{{ shape = "tumbler" }}, {{ shape = "pawn", material = "diffuse", color = [0.2, 0.5, 0.8] }},
           {{ shape = "file", file = "cube.stl", scale = 0.001 }}]
spp = 1
max_bounces = 6

[stages.scene.cameras]
width = 64
height = 48
elevations = [35, 70]
per_ring = [3, 1]
test_every = 4
"""


def _project(project, seed=0):
    cube = trimesh.creation.box(extents=(30, 30, 30))  # millimetres
    cube.export(project.root / "cube.stl")
    project.stages(STAGES.format(seed=seed))
    return project.root / "outputs" / "t" / "scene"


@pytest.mark.slow
def test_scene_writes_a_nerf_dataset_with_ground_truth(project):
    out = _project(project)
    code, _, err = project.cli("run")
    assert code == 0, err
    from rerun.chunk import RrdReader

    entities = {line.split()[0] for line in RrdReader(project.root / "outputs" / "t.rrd").stream().collect().summary().splitlines()}
    assert {"/scene/world/objects/00_tumbler", "/scene/world/cameras/0003/image", "/scene/world/cameras/0003/depth",
            "/scene/world/sensor/depth"} <= entities

    cams, files, doc = read_transforms(out / "transforms.json")
    assert len(cams) == 3 and doc["w"] == 64 and doc["h"] == 48 and "aabb" in doc
    test_cams, test_files, _ = read_transforms(out / "transforms_test.json")
    assert len(test_cams) == 1 and test_files[0].name == "0000.png"
    img = cv2.imread(str(files[0]))
    assert img.shape == (48, 64, 3) and img.std() > 5

    scene = json.loads((out / "gt" / "scene.json").read_text())
    assert [o["name"] for o in scene["objects"]] == ["00_tumbler", "01_pawn", "02_cube"]
    assert scene["objects"][2]["material"]["ior"] == 1.45
    assert (out / "gt" / "meshes" / "02_cube.obj").exists()
    board = json.loads((out / "gt" / "board.json").read_text())
    assert board["dictionary"] == "DICT_4X4_50" and len(board["markers"]) == 16

    first = np.load(out / "gt" / "depth" / "0001.npy")
    opaque = np.load(out / "gt" / "depth_opaque" / "0001.npy")
    mask = cv2.imread(str(out / "gt" / "mask" / "0001.png"), cv2.IMREAD_UNCHANGED)
    assert first.shape == (48, 64) and set(np.unique(mask)) <= {0, 1, 2, 3}
    table = mask == 0
    np.testing.assert_array_equal(first[table], opaque[table])
    glass = mask == 1
    assert glass.any() and (first[glass] < opaque[glass]).mean() > 0.9  # glass in front of what is behind
    pawn = mask == 2
    np.testing.assert_array_equal(first[pawn], opaque[pawn])  # opaque: both are its surface


def test_sensor_sees_through_glass_and_sees_opaque_objects(project):
    out = _project(project)
    assert project.cli("run", "--rerun", "off")[0] == 0
    sensor = out / "sensor"
    depth = np.load(sensor / "depth.npy")
    gt_first = np.load(sensor / "gt_depth.npy")
    gt_opaque = np.load(sensor / "gt_depth_opaque.npy")
    mask = cv2.imread(str(sensor / "mask.png"), cv2.IMREAD_UNCHANGED)
    cam = json.loads((sensor / "camera.json").read_text())
    assert (cam["w"], cam["h"], cam["fl_x"], cam["cx"]) == (516, 386, 552.5, 256.0)
    assert depth.shape == (386, 516)
    pawn = (mask == 2) & np.isfinite(depth)
    assert pawn.sum() > 100
    assert np.median(np.abs(depth[pawn] - gt_first[pawn])) < 0.002
    glass = (mask == 1) & np.isfinite(depth)
    # Through glass it reports what is behind (the table), never the glass surface itself.
    assert np.median(np.abs(depth[glass] - gt_opaque[glass])) < 0.002
    behind = gt_opaque[glass] - gt_first[glass]
    assert np.median(behind) > 0.004 and behind.max() > 0.08  # the tumbler's base and its rim
    holes = np.isnan(depth[mask == 1]).mean()
    assert 0.01 < holes < 0.9  # grazing rims and highlights have no depth


def test_same_seed_same_images_other_seed_other_images(project):
    out = _project(project)
    assert project.cli("run", "--rerun", "off")[0] == 0
    before = json.loads((out / ".pipeline.json").read_text())
    assert project.cli("run", "--rerun", "off", "--force", "scene")[0] == 0
    again = json.loads((out / ".pipeline.json").read_text())
    assert again["output"] == before["output"]  # every file bit-identical
    project.stages(STAGES.format(seed=1))
    assert project.cli("run", "--rerun", "off")[0] == 0
    other = json.loads((out / ".pipeline.json").read_text())
    assert other["files"]["images/0000.png"][2] != before["files"]["images/0000.png"][2]


def test_bad_object_is_a_one_line_stage_error(project):
    project.stages('[pipeline]\nname = "t"\ndevice = "cpu"\n[stages.scene]\nkind = "scene"\n'
                   'objects = [{ shape = "teapot" }]\n')
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 2
    assert "objects[0].shape 'teapot' is not in the library" in err and "Traceback" not in err
