"""The scene's parts: library objects, lights, rigs, placement and the printed board."""

import math

import cv2
import numpy as np
import pytest

from pipeline.cameras import look_at, phoxi_s
from pipeline.scenes import board as B, lights as L, objects as O, placement, rigs
from pipeline.scenes.renderer import PlacedObject, SceneRenderer, srgb8

GLASSWARE = ["wineglass", "tumbler", "bottle", "flask", "beaker"]


@pytest.mark.parametrize("shape", sorted(O.LIBRARY))
def test_library_objects_are_solids_a_yumi_can_grasp(shape):
    mesh = O.build(shape)
    assert mesh.is_volume and mesh.volume > 0
    lo, hi = mesh.bounds
    assert abs(lo[2]) < 1e-9 and np.allclose((lo[:2] + hi[:2]) / 2, 0, atol=1e-9)
    # Some horizontal cross-section is narrower than the gripper's 50 mm opening.
    widths = []
    for z in np.linspace(lo[2] + 0.002, hi[2] - 0.002, 30):
        section = mesh.section(plane_origin=(0, 0, z), plane_normal=(0, 0, 1))
        if section is not None:
            ext = section.bounds[1] - section.bounds[0]
            widths.append(min(ext[0], ext[1]))
    assert min(widths) < 0.05


@pytest.mark.parametrize("shape", GLASSWARE)
def test_glassware_has_walls_a_ray_crosses_four_times(shape):
    mesh = O.build(shape)
    assert O.LIBRARY[shape][1].ior == 1.45
    z = 0.4 * mesh.bounds[1][2] if shape != "wineglass" else 0.13
    r = SceneRenderer([PlacedObject(shape, mesh, np.eye(4), O.GLASS, 0.1)], B.make_board(px_per_m=100),
                      L.single(), device="cpu")
    # A straight horizontal line through the axis: outer wall, inner wall, inner wall, outer wall.
    # (At normal incidence on a surface of revolution the refracted ray does not bend.)
    _, _, count = r.refraction_path(np.array([[-0.3, 0.0, z]]), np.array([[1.0, 0.0, 0.0]]))
    assert count[0] == 4


def test_materials_and_mesh_files(tmp_path):
    import trimesh

    assert O.GLASS.ior == 1.45 and O.PLASTIC.ior == 1.49 and O.diffuse((1, 0, 0)).kind == "diffuse"
    trimesh.creation.box(extents=(20, 30, 40)).export(tmp_path / "b.ply")
    m = O.load_file(tmp_path / "b.ply", scale=0.001)
    np.testing.assert_allclose(m.extents, (0.02, 0.03, 0.04), atol=1e-9)
    assert abs(m.bounds[0][2]) < 1e-12


def test_light_array_has_the_single_lights_total_power():
    one, grid = L.single(radiance=30.0), L.array(5, radiance=30.0)
    assert len(grid) == 25
    assert L.total_power(grid) == pytest.approx(L.total_power(one), rel=1e-12)
    assert all(np.cross(p.u, p.v)[2] < 0 for p in one + grid)  # all face down


def test_workcell_grid_and_hemisphere_rigs():
    grid = rigs.workcell_grid(3)
    positions = np.array([p[:3, 3] for p in grid])
    assert len(grid) == 9 and np.allclose(positions[:, 2], 1.0)
    assert np.allclose(sorted(set(np.round(positions[:, 0], 6))), [-1.0, 0.0, 1.0])
    for p in grid:  # each looks at the centre of the table
        forward = -p[:3, 2]
        to_centre = -p[:3, 3] / np.linalg.norm(p[:3, 3])
        assert np.dot(forward, to_centre) > 1 - 1e-9
    with pytest.raises(ValueError):
        rigs.workcell_grid(14)
    ring = rigs.hemisphere(0.5, [30.0], 6, target=(0, 0, 0))
    elev = [math.degrees(math.asin(p[2, 3] / 0.5)) for p in ring]
    assert np.allclose(elev, 30.0)


def test_placement_is_seeded_and_objects_rest_on_the_table():
    meshes = [O.build("tumbler"), O.build("bottle"), O.build("pawn")]
    masses = [0.2, 0.3, 0.05]
    a = placement.drop(meshes, masses, np.random.default_rng(3), "clutter")
    b = placement.drop(meshes, masses, np.random.default_rng(3), "clutter")
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    s = placement.drop(meshes, masses, np.random.default_rng(3), "singulated")
    for mesh, pose in zip(meshes, s):
        world = mesh.vertices @ pose[:3, :3].T + pose[:3, 3]
        assert abs(world[:, 2].min()) < 2e-4
        assert pose[2, 2] > 0.999  # still upright
    centres = np.array([p[:2, 3] for p in s])
    assert min(np.linalg.norm(centres[i] - centres[j]) for i in range(3) for j in range(i)) > 0.1


def test_a_packed_layout_stands_side_by_side_and_a_pile_lies_together():
    meshes = [O.build("tumbler"), O.build("bottle"), O.build("beaker"), O.build("flask")]
    masses = [0.2, 0.3, 0.2, 0.2]
    packed = placement.drop(meshes, masses, np.random.default_rng(1), "packed")
    assert all(np.array_equal(x, y) for x, y in
               zip(packed, placement.drop(meshes, masses, np.random.default_rng(1), "packed")))
    for mesh, pose in zip(meshes, packed):
        assert pose[2, 2] > 0.99  # standing
        world = mesh.vertices @ pose[:3, :3].T + pose[:3, 3]
        assert abs(world[:, 2].min()) < 2e-3
    # Footprints apart, but close: each object's nearest neighbour within a few centimetres.
    radius = [float(np.max(np.linalg.norm(m.vertices[:, :2], axis=1))) for m in meshes]
    gaps = [[np.linalg.norm(packed[i][:2, 3] - packed[j][:2, 3]) - radius[i] - radius[j]
             for j in range(4) if j != i] for i in range(4)]
    assert min(min(g) for g in gaps) > -2e-3 and max(min(g) for g in gaps) < 0.05
    pile = placement.drop(meshes, masses, np.random.default_rng(1), "pile")
    assert max(np.linalg.norm(p[:2, 3]) for p in pile) < 0.2
    with pytest.raises(ValueError, match="layout"):
        placement.drop(meshes, masses, np.random.default_rng(1), "heap")


def test_board_json_corners_are_where_the_markers_are_seen():
    board = B.make_board()
    r = SceneRenderer([], board, L.single(), device="cpu")
    cam = phoxi_s().with_pose(look_at((0.03, -0.02, 0.95), (0, 0, 0)))
    img = srgb8(r.render(cam, spp=4, max_bounces=2))
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    corners, ids, _ = detector.detectMarkers(gray)
    assert ids is not None and len(ids) >= 14
    K, w2c = cam.to_opencv()
    truth = {m["id"]: np.array(m["corners"]) for m in board.to_json()["markers"]}
    errors = []
    for c, i in zip(corners, ids.ravel()):
        pts = truth[int(i)]
        cam_pts = pts @ w2c[:3, :3].T + w2c[:3, 3]
        proj = cam_pts @ K.T
        proj = proj[:, :2] / proj[:, 2:]
        errors.append(np.linalg.norm(proj - c[0], axis=1))
    assert np.median(np.concatenate(errors)) < 0.5  # pixels
