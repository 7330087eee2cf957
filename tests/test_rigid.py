"""Angles between rotations, as every pose error in the pipeline is measured."""

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.calibration.rigid import pose_errors, rotation_angles_deg, rotation_error_deg


def test_small_angles_are_read_exactly_even_from_float32_rotations():
    """Rotations stored in float32 (as transforms.json and the trainer hold them) are a little
    off the orthogonal; the angle between a rotation and itself is still 0, and a 0.005 degree
    turn reads 0.005 degrees (arccos of the trace read about 0.01 degrees for both)."""
    rng = np.random.default_rng(0)
    rots = Rotation.random(64, random_state=1).as_matrix().astype(np.float32).astype(np.float64)
    assert np.abs(rotation_angles_deg(rots, rots)).max() < 1e-6
    axes = rng.normal(size=(64, 3))
    turns = Rotation.from_rotvec(np.radians(0.005) * axes / np.linalg.norm(axes, axis=1, keepdims=True)).as_matrix()
    turned = (turns @ rots).astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(rotation_angles_deg(rots, turned), 0.005, atol=2e-4)


def test_angles_over_the_whole_range_and_pose_errors():
    for deg in (0.0, 1.0, 45.0, 90.0, 135.0, 179.0):
        r = Rotation.from_rotvec(np.radians(deg) * np.array([0.6, 0.0, 0.8])).as_matrix()
        assert abs(rotation_error_deg(np.eye(3), r) - deg) < 1e-9
    a = np.tile(np.eye(4), (2, 1, 1))
    b = a.copy()
    b[1, :3, :3] = Rotation.from_rotvec([0.0, 0.0, np.radians(2.0)]).as_matrix()
    b[1, :3, 3] = [0.003, 0.004, 0.0]
    rot, dist = pose_errors(a, b)
    np.testing.assert_allclose(rot, [0.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(dist, [0.0, 0.005], atol=1e-12)
