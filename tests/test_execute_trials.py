"""Grasp trials of the YuMi in pybullet on a glass cylinder: what a good grasp, a miss, an
unreachable pose and a blocked approach each come to, and that a seed fixes a trial."""

import numpy as np
import pytest

from pipeline.scenes.objects import revolve
from pipeline.sim.trial import Grasp, nearest_object, run_trial

CYLINDER = (0.05, 0.02)
"""Where the glass cylinder stands (x, y): 36 mm across, 80 mm tall, 2 mm wall."""
DOWN = np.array([0.0, 0.0, -1.0])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    import trimesh

    from pipeline.robots.yumi.urdf import write_urdf
    from pipeline.sim.ik import IkSolver
    from pipeline.sim.world import SimConfig, load_scene, robot_base_pose, write_scene

    root = tmp_path_factory.mktemp("execute")
    cylinder = revolve([(0, 0), (0.018, 0), (0.018, 0.08), (0.016, 0.08), (0.016, 0.004), (0, 0.004)])
    wall = trimesh.creation.box((0.06, 0.02, 0.12))
    wall.apply_translation((0, 0, 0.06))
    at = np.eye(4)
    at[:2, 3] = CYLINDER
    beside = np.eye(4)
    beside[:3, 3] = [0.25, 0.0, 0.0]  # a tall block, far from the cylinder unless moved
    write_scene(root / "gt", [("cylinder", cylinder, at, 0.1), ("block", wall, beside, 0.3)])
    objects, table_friction = load_scene(root / "gt", root / "decomposed")
    sim = SimConfig()
    urdf = write_urdf(root / "yumi.urdf")
    ik = IkSolver(urdf, robot_base_pose(sim))
    yield objects, table_friction, urdf, sim, ik
    ik.close()


def _trial(world, centre, closing=(0.0, 1.0, 0.0), approach=DOWN, seed=0, objects=None, opening=None):
    objs, table_friction, urdf, sim, ik = world
    objs = objects or objs
    grasp = Grasp(np.asarray(centre, float), np.asarray(closing, float), np.asarray(approach, float), opening)
    contacts = grasp.centre + np.outer([-1, 1], grasp.closing) * 0.018
    return run_trial(objs, table_friction, urdf, sim, ik, grasp, nearest_object(objs, contacts), seed)


@pytest.mark.slow
def test_grasp_through_the_centre_lifts_the_cylinder_nine_times_in_ten(world):
    centre = [*CYLINDER, 0.05]
    results = [_trial(world, centre, seed=s) for s in range(10)]
    lifted = [r for r in results if r.outcome == "lifted"]
    assert len(lifted) >= 9, [(r.outcome, r.detail) for r in results]
    for r in lifted:
        assert r.target == r.held == "cylinder" and r.lift_height >= 0.08
        assert r.finger_contacts["r"] > 0 and r.finger_contacts["l"] > 0
        assert 0.03 < r.opening_after_close < 0.04  # closed on 36 mm of glass


@pytest.mark.slow
def test_the_jaws_open_to_the_grasps_opening(world):
    # 36 mm of glass: jaws opened to 46 mm pass beside it and lift it; opened to 30 mm the fingers
    # come down on its rim and nothing is lifted.
    centre = [*CYLINDER, 0.05]
    assert _trial(world, centre, opening=0.046).outcome == "lifted"
    narrow = _trial(world, centre, opening=0.03)
    assert narrow.outcome != "lifted" and narrow.opening_after_close is not None, (narrow.outcome, narrow.detail)


def test_grasp_beside_the_object_misses(world):
    r = _trial(world, [CYLINDER[0] + 0.05, CYLINDER[1], 0.05])
    assert r.outcome == "missed" and r.target is None and r.opening_after_close < 0.002


def test_pose_out_of_reach_is_unreachable(world):
    r = _trial(world, [1.2, 0.0, 0.05])
    assert r.outcome == "unreachable" and r.arm is None


def test_approach_through_another_object_collides(world):
    import dataclasses

    objs = world[0]
    # Stand the block (20 mm thick) 10 mm from the cylinder's side, where one finger comes down
    # (the open fingers span 25 to 36 mm from the grasp's centre).
    block = objs[1]
    moved = np.eye(4)
    moved[:3, 3] = [CYLINDER[0], CYLINDER[1] + 0.018 + 0.010 + 0.010, 0.0]
    objects = [objs[0], dataclasses.replace(block, pose=moved)]
    r = _trial(world, [*CYLINDER, 0.05], objects=objects)
    assert r.outcome == "collided" and r.collided_with == "block", (r.outcome, r.detail)


@pytest.mark.slow
def test_a_seed_fixes_the_trial(world):
    centre = [*CYLINDER, 0.05]
    a, b = (_trial(world, centre, seed=3).to_json() for _ in range(2))
    c = _trial(world, centre, seed=4).to_json()
    for r in (a, b, c):
        r.pop("wall_seconds")
    assert a == b
    assert a != c  # another seed, another execution error


def test_the_target_is_found_on_large_faces_too(world):
    # The block is 12 triangles: a point on a face's middle lies 3 cm from every vertex.
    objs = world[0]
    block = objs[1]
    face_middle = block.pose[:3, 3] + [0.03, 0.0, 0.06]  # its +x face, halfway up
    assert block.surface_distance(face_middle)[0] < 0.002
    assert nearest_object(objs, np.array([face_middle, face_middle + [0.0, 0.005, 0.0]])) == 1
    assert nearest_object(objs, np.array([[0.6, 0.6, 0.05]])) is None


def test_an_object_too_heavy_for_the_grip_slips(world):
    import dataclasses

    # 20 N per finger at friction 0.6 holds about 24 N: a 5 kg cylinder (49 N) stays down.
    heavy = [dataclasses.replace(world[0][0], mass=5.0), world[0][1]]
    r = _trial(world, [*CYLINDER, 0.05], objects=heavy)
    assert r.outcome == "slipped" and r.held == "cylinder" and r.lift_height < 0.08, (r.outcome, r.lift_height)
