"""PoseCorrections.hold_frame: the corrections' common similarity is taken out, what differs
between the cameras is kept."""

import numpy as np
import pytest
import taichi as ti
from scipy.spatial.transform import Rotation

from pipeline.cameras import look_at


@pytest.fixture(scope="module", autouse=True)
def _taichi():
    ti.init(arch=ti.cpu, offline_cache=True, log_level=ti.WARN)


def _cameras(n=12, seed=0):
    rng = np.random.default_rng(seed)
    eyes = rng.normal(size=(n, 3))
    eyes[:, 2] = np.abs(eyes[:, 2]) + 0.3
    eyes *= 0.6 / np.linalg.norm(eyes, axis=1, keepdims=True)
    return np.array([look_at(e, (0.0, 0.0, 0.0)) for e in eyes])


@pytest.mark.parametrize("pivot", [0.0, 0.3])
def test_a_common_similarity_is_taken_out_and_own_corrections_kept(pivot):
    from pipeline.nerf.pose_corrections import PoseCorrections

    c2w = _cameras()
    n = len(c2w)
    pc = PoseCorrections(c2w, np.tile([300.0, 300.0, 160.0, 120.0], (n, 1)), pivot=np.full(n, pivot))
    rng = np.random.default_rng(1)
    own = np.concatenate([rng.normal(size=(n, 3)) * 1e-3, rng.normal(size=(n, 3)) * 1e-3], 1)
    pc.twist.from_numpy(own.astype(np.float32))
    target = pc.poses()
    pc.hold_frame()
    reference = pc.poses()  # the own corrections with their common part taken out
    # The same cameras, then all moved together: scaled 0.3 %, turned 0.2 degrees, shifted 2 mm.
    turn = Rotation.from_rotvec(np.radians(0.2) * np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]))
    together = target.copy()
    together[:, :3, :3] = turn.as_matrix() @ target[:, :3, :3]
    together[:, :3, 3] = 1.003 * target[:, :3, 3] @ turn.as_matrix().T + np.array([0.002, -0.001, 0.0015])
    twist = np.empty((n, 6))
    twist[:, :3] = Rotation.from_matrix(together[:, :3, :3] @ np.transpose(c2w[:, :3, :3], (0, 2, 1))).as_rotvec()
    swing = pivot * (np.einsum("nij,nj->ni", Rotation.from_rotvec(twist[:, :3]).as_matrix(), c2w[:, :3, 2])
                     - c2w[:, :3, 2])
    twist[:, 3:] = together[:, :3, 3] - c2w[:, :3, 3] - swing
    pc.twist.from_numpy(twist.astype(np.float32))
    np.testing.assert_allclose(pc.poses(), together, atol=2e-6)  # the twist above is the moved cameras
    pc.hold_frame()
    held = pc.poses()
    # Moving all cameras together changes nothing once the frame is held.
    np.testing.assert_allclose(held, reference, atol=2e-6)
    # The given and the held cameras share their frame: the best similarity between them is none.
    from pipeline.calibration.rigid import frame_similarity

    scale, rot, shift = frame_similarity(c2w, held)
    assert abs(scale - 1) < 1e-5 and np.abs(rot - np.eye(3)).max() < 1e-5 and np.abs(shift).max() < 1e-5
    # What differs between the cameras stays: their own corrections are still there.
    assert np.abs(held[:, :3, 3] - c2w[:, :3, 3]).max() > 1e-3
    pc.hold_frame()
    np.testing.assert_allclose(pc.poses(), held, atol=1e-6)  # already in the given frame


def test_the_frame_turns_with_the_cameras_orientations_not_their_centres():
    """Centres turned about the scene all together, orientations left (a board's calibration
    errs so): the frame's turn is the orientations' (none), where the centres' similarity would
    report the centres' turn; a true similarity of the whole poses is found either way."""
    from pipeline.calibration.rigid import frame_similarity, moved_by_similarity, similarity

    c2w = _cameras(16)
    turn = Rotation.from_rotvec(np.radians(0.08) * np.array([0.6, -0.8, 0.0])).as_matrix()
    orbited = c2w.copy()
    orbited[:, :3, 3] = c2w[:, :3, 3] @ turn.T
    scale, rot, shift = frame_similarity(c2w, orbited)
    assert Rotation.from_matrix(rot).magnitude() < 1e-9
    assert np.degrees(Rotation.from_matrix(similarity(c2w[:, :3, 3], orbited[:, :3, 3])[1]).magnitude()) > 0.079
    moved = moved_by_similarity(c2w, 1.002, turn, np.array([0.01, -0.02, 0.005]))
    scale, rot, shift = frame_similarity(c2w, moved)
    np.testing.assert_allclose(rot, turn, atol=1e-9)
    assert abs(scale - 1.002) < 1e-9 and np.abs(shift - [0.01, -0.02, 0.005]).max() < 1e-9


def test_a_few_badly_placed_cameras_do_not_move_the_frame():
    """Cameras with small errors and three far off (6 mm and 0.4 degrees, a calibration's long
    tail): the robust fit finds the true similarity to a fraction of the small errors, where
    equal weights would be pulled by the three."""
    from pipeline.calibration.rigid import frame_similarity, moved_by_similarity

    c2w = _cameras(40, seed=3)
    rng = np.random.default_rng(4)
    noisy = c2w.copy()
    noisy[:, :3, 3] += rng.normal(size=(40, 3)) * 2e-4
    noisy[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(40, 3)) * np.radians(0.01)).as_matrix() @ noisy[:, :3, :3]
    for i in range(3):
        noisy[i, :3, 3] += [0.006, 0.0, 0.0]
        noisy[i, :3, :3] = Rotation.from_rotvec([0.0, np.radians(0.4), 0.0]).as_matrix() @ noisy[i, :3, :3]
    turn = Rotation.from_rotvec(np.radians(0.5) * np.array([0.0, 0.6, 0.8])).as_matrix()
    moved = moved_by_similarity(c2w, 1.01, turn, np.array([0.02, 0.01, -0.03]))
    scale, rot, shift = frame_similarity(noisy, moved)
    found = moved_by_similarity(noisy, scale, rot, shift)
    frame = moved_by_similarity(c2w, scale, rot, shift)
    # The frame found, applied to the exact cameras, puts them within 0.2 mm of where they go
    # (the small errors alone are 0.35 mm a camera).
    assert np.linalg.norm(frame[:, :3, 3] - moved[:, :3, 3], axis=1).max() < 2e-4
    assert np.degrees(Rotation.from_matrix(rot @ turn.T).magnitude()) < 0.005
    assert abs(scale - 1.01) < 2e-4
    # An equal-weight fit of the same cameras (the reweighting's first round) is off by twice
    # as much (0.64 mm).
    w_frame = moved_by_similarity(c2w, *frame_similarity(noisy, moved, iterations=1))
    assert np.linalg.norm(w_frame[:, :3, 3] - moved[:, :3, 3], axis=1).max() > 4e-4
    assert np.isfinite(found).all()


def test_a_focal_correction_dollies_each_camera_and_the_held_frame_keeps_the_rest():
    """With refine_focal, a focal scale exp(rho) moves each camera back along its axis by its
    dolly distance times (exp(rho) - 1); holding the frame then takes out that common move (a
    scale of the cameras about the scene) with the rest of the common similarity."""
    from pipeline.calibration.rigid import frame_similarity
    from pipeline.nerf.pose_corrections import PoseCorrections

    c2w = _cameras()
    n = len(c2w)
    dolly = np.linspace(0.5, 0.7, n)
    pc = PoseCorrections(c2w, np.tile([300.0, 300.0, 160.0, 120.0], (n, 1)), refine_focal=True, dolly=dolly)
    rng = np.random.default_rng(2)
    own = np.concatenate([rng.normal(size=(n, 3)) * 1e-3, rng.normal(size=(n, 3)) * 1e-3], 1)
    pc.twist.from_numpy(own.astype(np.float32))
    pc.log_focal.from_numpy(np.array([0.05], np.float32))
    poses = pc.poses()
    turned_z = np.einsum("nij,nj->ni", Rotation.from_rotvec(own[:, :3]).as_matrix(), c2w[:, :3, 2])
    want = c2w[:, :3, 3] + own[:, 3:] + dolly[:, None] * (np.exp(0.05) - 1) * turned_z
    np.testing.assert_allclose(poses[:, :3, 3], want, atol=2e-6)
    np.testing.assert_allclose(pc.corrected_intrinsics()[:, :2], 300.0 * np.exp(0.05), rtol=1e-6)
    pc.hold_frame()
    held = pc.poses()
    scale, rot, shift = frame_similarity(c2w, held)
    assert abs(scale - 1) < 1e-5 and np.abs(rot - np.eye(3)).max() < 1e-5 and np.abs(shift).max() < 1e-5
    # The cameras' own corrections stay: the held poses still differ from the given ones.
    assert np.abs(held[:, :3, 3] - c2w[:, :3, 3]).max() > 1e-3
