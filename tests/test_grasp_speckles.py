"""Speckle removal before grasp planning: a floater goes, an object and the table stay; what goes is
never grasped but stays an obstacle."""

import numpy as np

from pipeline.grasp.speckles import remove_speckles


def test_floaters_go_objects_and_table_stay():
    depth = np.full((120, 160), 0.70, np.float32)
    depth[10:15, 10:15] = 0.55          # a 25-pixel floater 15 cm above the table
    depth[60:90, 60:90] = 0.62          # a 900-pixel object
    depth[40:42, 100:102] = np.nan      # a hole stays a hole
    depth[100:104, 130:134] = 0.695     # a 16-pixel bump 5 mm proud: part of the table
    out, removed = remove_speckles(depth, 150)
    assert removed == 25 and np.isnan(out[10:15, 10:15]).all()
    assert np.array_equal(out[60:90, 60:90], depth[60:90, 60:90])
    assert np.isnan(out[40:42, 100:102]).all() and np.isfinite(out).sum() == depth.size - 25 - 4
    assert out.dtype == np.float32
    same, none = remove_speckles(depth, 0)
    assert none == 0 and same is depth
    _, removed = remove_speckles(depth, 1000)  # the object is small enough now
    assert removed == 25 + 900


def _block_and_post():
    """A 30 mm block, 4 cm tall, under a camera 0.7 m above the table, and 30 mm from its centre a
    thin post 5 cm tall, 10 x 10 pixels from above: the post stands more than 1 cm apart from
    all round it, a speckle, though it is real (a pawn's head, a tee's branch)."""
    from pipeline.cameras import Camera

    camera = Camera.from_json({"w": 160, "h": 120, "fl_x": 552.5, "fl_y": 552.5, "cx": 80.0, "cy": 60.0,
                               "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.7], [0, 0, 0, 1]]})
    depth = np.full((120, 160), 0.70, np.float32)
    depth[48:72, 68:92] = 0.66
    depth[55:65, 99:109] = 0.65
    return camera, depth


def test_a_speckle_is_never_grasped_but_the_gripper_clears_it():
    from pipeline.grasp.collision import check_grasps, depth_to_points
    from pipeline.grasp.planner import plan_grasps

    camera, depth = _block_and_post()
    clean, removed = remove_speckles(depth, 150)
    assert removed == 100
    post = np.full_like(depth, np.nan)
    post[55:65, 99:109] = depth[55:65, 99:109]
    post_points = depth_to_points(post, camera.fx, camera.fy, camera.cx, camera.cy, camera.c2w)

    def free_and_on_post(planned):
        free = ~planned.colliding
        hits = check_grasps(planned.centre[free], planned.closing[free], planned.approach[free],
                            np.full(int(free.sum()), 0.05), post_points, margin=0.0)
        return int(free.sum()), int(hits.colliding.sum())

    # Without the speckle as an obstacle, grasps that bring a finger down on the post pass.
    free, on_post = free_and_on_post(plan_grasps(clean, camera, 300, np.random.default_rng(0)))
    assert free > 0 and on_post > 0
    planned = plan_grasps(clean, camera, 300, np.random.default_rng(0), obstacles=depth)
    free, on_post = free_and_on_post(planned)
    assert free > 0 and on_post == 0
    # No grasp closes on the post itself: every contact lies no higher than the block's top.
    contacts = np.concatenate([planned.p1[planned.found], planned.p2[planned.found]])
    assert len(contacts) and np.all(contacts[:, 2] < 0.0405)


def test_grasps_go_down_from_a_speckle_on_top_not_from_the_hole_it_leaves():
    # A pawn: a 37 mm base 15 mm tall, and on it a head 10 x 10 pixels standing 35 mm above the
    # base (a speckle). Its hole is inpainted at the base's height; grasp depths measured from
    # there (15-50 mm below the base's top) all put the fingertips into the table.
    from pipeline.cameras import Camera
    from pipeline.grasp.planner import plan_grasps

    camera = Camera.from_json({"w": 160, "h": 120, "fl_x": 552.5, "fl_y": 552.5, "cx": 80.0, "cy": 60.0,
                               "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.7], [0, 0, 0, 1]]})
    depth = np.full((120, 160), 0.70, np.float32)
    depth[45:75, 65:95] = 0.685
    depth[55:65, 75:85] = 0.65
    clean, removed = remove_speckles(depth, 150)
    assert removed == 100
    planned = plan_grasps(clean, camera, 300, np.random.default_rng(0), obstacles=depth)
    free = ~planned.colliding & planned.found
    assert free.sum() >= 10
    # Every free grasp holds the base, below the head, with its fingertips above the table.
    z = planned.image.depth[free]
    assert (z > 0.665 - 1e-9).all() and (z < 0.70).all()
