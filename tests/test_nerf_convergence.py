"""The early-stop signal's pieces and the floater signal on hand-made density grids."""

import numpy as np

from pipeline.nerf.convergence import changed_share, overhead_camera
from pipeline.nerf.floaters import blocked_near_cameras


def test_changed_share_counts_moved_appeared_and_vanished_pixels():
    a = np.array([1.0, 1.0, np.nan, 1.0, np.nan])
    b = np.array([1.001, 1.01, 1.0, np.nan, np.nan])
    # Of the 4 pixels with a depth in either: one moved by 10 mm, one appeared, one vanished.
    assert changed_share(a, b, 0.002) == 0.75
    assert changed_share(a, a, 0.002) == 0.0
    assert changed_share(np.full(3, np.nan), np.full(3, np.nan), 0.002) == 0.0


def test_overhead_camera_sees_the_whole_floor_of_the_box():
    box = np.array([[-0.2, 0.1, 0.0], [0.6, 0.5, 0.3]])
    cam = overhead_camera(box)
    w2c = np.linalg.inv(cam.c2w)
    for x in (box[0][0], box[1][0]):
        for y in (box[0][1], box[1][1]):
            p = w2c @ np.array([x, y, box[0][2], 1.0])
            assert p[2] < 0  # in front (OpenGL: the camera looks along -z)
            u = cam.fx * p[0] / -p[2] + cam.cx
            v = -cam.fy * p[1] / -p[2] + cam.cy
            assert -1e-6 <= u <= cam.width + 1e-6 and -1e-6 <= v <= cam.height + 1e-6


def test_blocked_near_cameras_finds_density_just_in_front_of_one_camera():
    box = np.array([[-0.5, -0.5, 0.0], [0.5, 0.5, 0.5]])
    density = np.zeros((50, 50, 25), np.float32)
    density[:, :, 0] = 100.0  # the table: far from both cameras
    eye_a, eye_b = np.array([0.0, -0.45, 0.3]), np.array([0.0, 0.45, 0.3])
    # A slab of density 5 cm in front of camera a, across its whole view.
    density[:, 5:8, 5:25] = 100.0
    from pipeline.cameras import look_at

    c2w = np.stack([look_at(eye_a, (0, 0, 0)), look_at(eye_b, (0, 0, 0))])
    intr = np.array([[40.0, 40.0, 32.0, 24.0]] * 2)
    blocked = blocked_near_cameras(density, box, c2w, intr, 64, 48, 15.0)
    assert blocked[0] > 0.5 and blocked[1] == 0.0
