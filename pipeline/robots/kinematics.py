"""Forward kinematics of a serial chain of revolute joints about their child frames' z axes, in
numpy: the check on pybullet's inverse kinematics, and the test of the tabulated numbers."""

from __future__ import annotations

import numpy as np


def rpy_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll, pitch, yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def transform(xyz, rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) from a URDF origin."""
    t = np.eye(4)
    t[:3, :3] = rpy_matrix(rpy)
    t[:3, 3] = xyz
    return t


def rot_z(angle: float) -> np.ndarray:
    t = np.eye(4)
    c, s = np.cos(angle), np.sin(angle)
    t[:2, :2] = [[c, -s], [s, c]]
    return t


def chain_fk(origins: list[np.ndarray], q) -> list[np.ndarray]:
    """Frames (4, 4) of every child link, in the chain's base frame: origins[k] is joint k's
    origin in its parent's frame, q[k] its angle."""
    frames, t = [], np.eye(4)
    for origin, angle in zip(origins, q):
        t = t @ origin @ rot_z(angle)
        frames.append(t)
    return frames


def matrix_to_quat(r: np.ndarray) -> list[float]:
    """(x, y, z, w), pybullet's and Rerun's order, of a rotation matrix (3, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(r)[:3, :3]).as_quat().tolist()


def pose_from(position, quaternion) -> np.ndarray:
    """(4, 4) from a position and an (x, y, z, w) quaternion, as pybullet reports them."""
    from scipy.spatial.transform import Rotation

    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(quaternion).as_matrix()
    pose[:3, 3] = position
    return pose
