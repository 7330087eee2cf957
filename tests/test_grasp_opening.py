"""The jaws' opening on the approach: fully open, or where that collides the contact width plus
a margin each side, checked for collisions as it will be executed, so that a finger fits inside
a thin-walled vessel to pinch its rim."""

import numpy as np

from pipeline.grasp.planner import CollisionConfig, jaw_openings, plan_grasps
from test_grasp_sampler import TABLE, table_xy, top_camera

OUTER, INNER, HEIGHT, BOTTOM = 0.024, 0.0205, 0.082, 0.004
"""A beaker: 48 mm across, 2 mm walls (3.5 mm at the lip), 82 mm tall, its inside floor 4 mm up."""


def beaker_depth(cam):
    x, y = table_xy(cam)
    r_top = np.hypot(x, y) * (TABLE - HEIGHT) / TABLE  # radius at the rim's height
    depth = np.full(x.shape, TABLE, np.float32)
    depth[r_top < OUTER] = TABLE - HEIGHT
    depth[r_top < INNER] = TABLE - BOTTOM
    return depth


def test_the_openings_tried_are_fully_open_then_the_contact_width_plus_each_margin():
    width = np.array([0.004, 0.02, 0.035, 0.01])
    found = np.array([True, True, True, False])
    full, wide, narrow = jaw_openings(width, found, 0.05, [0.01, 0.02])
    np.testing.assert_allclose(full, 0.05)
    np.testing.assert_allclose(wide, [0.044, 0.05, 0.05, 0.05])
    np.testing.assert_allclose(narrow, [0.024, 0.04, 0.05, 0.05])
    assert len(jaw_openings(width, found, 0.05, [])) == 1


def rim_pinches(margins):
    cam = top_camera()
    g = plan_grasps(beaker_depth(cam), cam, 400, np.random.default_rng(0),
                    collision=CollisionConfig(opening_margins=margins))
    r = np.hypot(g.centre[:, 0], g.centre[:, 1])
    rim = g.found & (np.abs(r - 0.5 * (INNER + OUTER)) < 0.004) & (g.width < 0.01)
    return g, rim


def test_a_finger_fits_inside_a_beaker_to_pinch_its_rim():
    # Fully open (50 mm), the finger inside the 41 mm bore reaches within a few millimetres of the
    # far wall, so only the exactly radial pinches clear it; opened less, several times as many
    # do, and every grasp free fully open stays so.
    full, rim_full = rim_pinches([])
    g, rim = rim_pinches(CollisionConfig().opening_margins)
    # The same candidates either way (the sampler runs first), ranked apart: matched by their pixels.
    same = np.lexsort((full.image.depth, full.image.angle, full.image.centre[:, 1], full.image.centre[:, 0]))
    mine = np.lexsort((g.image.depth, g.image.angle, g.image.centre[:, 1], g.image.centre[:, 0]))
    np.testing.assert_array_equal(full.image.centre[same], g.image.centre[mine])
    free_full = np.zeros(len(g), bool)
    free_full[mine] = (rim_full & ~full.colliding)[same]
    free = rim & ~g.colliding
    assert rim.sum() > 20 and free.sum() > 3 * max(free_full.sum(), 1), (int(free.sum()), int(free_full.sum()))
    assert not (free_full & g.colliding).any()
    assert (full.opening == 0.05).all() and (g.opening[free_full] == 0.05).all()
    narrowed = free & ~free_full
    np.testing.assert_allclose(g.opening[narrowed] - g.width[narrowed], 0.04, atol=0.02 + 1e-9)
    assert (g.opening[narrowed] < 0.05).all()
