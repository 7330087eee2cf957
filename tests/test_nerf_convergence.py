"""The early-stop signal's pieces, and the health signals on hand-made density grids."""

import numpy as np

from pipeline.nerf.convergence import changed_share, overhead_camera
from pipeline.nerf.health import floor_coverage, footprint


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


def test_floor_coverage_and_footprint_of_a_table_with_a_hole_and_a_floater():
    box = np.array([[-0.5, -0.5, -0.01], [0.5, 0.5, 0.49]])
    density = np.zeros((50, 50, 25), np.float32)
    density[:, :, 0] = 100.0  # the table, in the box's bottom 2 cm
    density[:10, :, 0] = 1.0  # a fifth of it left out...
    density[:10, :, 2] = 100.0  # ...and a haze floating 5 cm above it, above the table's layer
    density[20:25, 20:25, 1:5] = 100.0  # an object standing on the table
    assert floor_coverage(density, box, 15.0) == 0.8
    assert footprint(density, box, 15.0) == (10 * 50 + 5 * 5) / 2500


def test_coarse_to_fine_level_weights_open_one_level_after_another():
    from types import SimpleNamespace

    from pipeline.nerf.trainer import Trainer

    seen = []
    field = SimpleNamespace(cfg=SimpleNamespace(levels=4), level_weights=None)
    field.set_level_weights = lambda w: (seen.append(None if w is None else np.round(w, 6)),
                                         setattr(field, "level_weights", w))
    fake = SimpleNamespace(field=field, cfg=SimpleNamespace(level_ramp=0.5, iterations=600))
    fake._progress = lambda it, fraction: Trainer._progress(fake, it, fraction)
    for it in (0, 50, 100, 200, 300):
        Trainer._ramp_levels(fake, it)
    # alpha = 1 + 3 * it / 300: level 0 always on, level l on once alpha passes l + 1.
    np.testing.assert_allclose(seen[0], [1, 0, 0, 0])
    np.testing.assert_allclose(seen[1], [1, 0.5, 0, 0])
    np.testing.assert_allclose(seen[2], [1, 1, 0, 0])
    np.testing.assert_allclose(seen[3], [1, 1, 1, 0])
    assert seen[4] is None and field.level_weights is None  # the ramp over: all levels unscaled


def test_view_directions_scale_in_place():
    import taichi as ti

    from kernels.nerf import view_ramp

    ti.init(arch=ti.cpu, offline_cache=True, log_level=ti.WARN)
    d = ti.ndarray(ti.f32, shape=(4, 3))
    d.from_numpy(np.ones((4, 3), np.float32))
    view_ramp.scale_directions(d, 3, 0.25)
    np.testing.assert_allclose(d.to_numpy()[:, 0], [0.25, 0.25, 0.25, 1.0])
