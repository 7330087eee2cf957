"""The YuMi's arms as kinematic chains: joint origins from the tables, forward kinematics of the
flange and the gripper's tool centre point (between the fingertips)."""

from __future__ import annotations

import numpy as np

from pipeline.robots.kinematics import chain_fk, rot_z, transform
from pipeline.robots.yumi import tables as T

ARMS = ("r", "l")


def joint_origins(arm: str) -> list[np.ndarray]:
    """(4, 4) origin of each of the arm's 7 joints in its parent link; the first is its mount on
    the body."""
    if arm not in ARMS:
        raise ValueError(f"arm must be 'r' or 'l', not {arm!r}")
    mount = transform(*T.MOUNTS[arm])
    return [mount] + [transform(j.xyz, j.rpy) for j in T.ARM[1:]]


def flange_to_tcp() -> np.ndarray:
    """The tool centre point (fingertips' centre; x closing, z pointing out of the gripper) in
    the flange frame."""
    return transform((0.0, 0.0, T.GRIPPER_MOUNT_Z)) @ rot_z(np.pi) @ transform((0.0, 0.0, T.TCP_Z))


def flange_pose(arm: str, q) -> np.ndarray:
    """(4, 4) flange (yumi_link_7) in yumi_body for 7 joint angles in chain order."""
    return chain_fk(joint_origins(arm), q)[-1]


def tcp_pose(arm: str, q) -> np.ndarray:
    return flange_pose(arm, q) @ flange_to_tcp()
