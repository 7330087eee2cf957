"""The YuMi's numbers, tabulated from the public Örebro / Berkeley URDFs (joint origins, axes and
limits; placeholder masses) and the smart gripper's measured meshes. Lengths in metres, angles in
radians. Every joint is revolute about z of its child frame; the left arm repeats the right one
after its own mount.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

PI = math.pi


@dataclass(frozen=True)
class JointRow:
    name: str
    """Joint name without the arm suffix (yumi_joint_1 ... yumi_joint_7)."""
    xyz: tuple[float, float, float]
    """Origin in the parent link's frame."""
    rpy: tuple[float, float, float]
    """Fixed-axis roll, pitch, yaw of the child frame (URDF convention: Rz(y) Ry(p) Rx(r))."""
    lower: float
    upper: float
    velocity: float
    """rad/s."""
    radius: float
    """Radius of the link's collision cylinder (not in the URDFs: the YuMi's arm tapers from
    about 10 cm at the shoulder to 6 cm at the wrist)."""


# The chain order is the physical order: ABB's 7th axis (yumi_joint_7) sits third.
ARM: tuple[JointRow, ...] = (
    JointRow("yumi_joint_1", (0.05355, -0.0725, 0.41492), (-0.9795, -0.5682, -2.3155), -2.94088, 2.94088, 3.1416, 0.050),
    JointRow("yumi_joint_2", (0.03, 0.0, 0.1), (PI / 2, 0.0, 0.0), -2.50455, 0.75922, 3.1416, 0.045),
    JointRow("yumi_joint_7", (-0.03, 0.17283, 0.0), (-PI / 2, 0.0, 0.0), -2.94088, 2.94088, 3.1416, 0.042),
    JointRow("yumi_joint_3", (-0.04188, 0.0, 0.07873), (PI / 2, -PI / 2, 0.0), -2.15548, 1.39626, 3.1416, 0.040),
    JointRow("yumi_joint_4", (0.0405, 0.16461, 0.0), (-PI / 2, 0.0, 0.0), -5.06145, 5.06145, 6.9813, 0.037),
    JointRow("yumi_joint_5", (-0.027, 0.0, 0.10039), (PI / 2, 0.0, 0.0), -1.53589, 2.40855, 6.9813, 0.035),
    JointRow("yumi_joint_6", (0.027, 0.029, 0.0), (-PI / 2, 0.0, 0.0), -3.99680, 3.99680, 6.9813, 0.030),
)
"""The right arm from yumi_body to the flange (yumi_link_7_r)."""

MOUNTS = {
    "r": ((0.05355, -0.07250, 0.41492), (-0.9795, -0.5682, -2.3155)),
    "l": ((0.05355, 0.07250, 0.41492), (0.9781, -0.5716, 2.3180)),
}
"""yumi_body -> yumi_link_1 of each arm (the first joint's origin)."""

ARM_EFFORT = 300.0
"""N m; the URDFs' placeholder."""
JOINT_DAMPING = 0.5
LINK_MASS = 2.0
BODY_MASS = 15.0

# The body as a box (the ABB datasheet's footprint, 399 x 497 mm, 571 mm tall, set back from the
# shoulders so that it stays clear of the arms).
BODY_SIZE = (0.30, 0.40, 0.40)
BODY_CENTRE = (-0.12, 0.0, 0.20)

# ABB joint order j1..j6 then the 7th axis; the chain order above is j1, j2, j7, j3, j4, j5, j6.
ABB_TO_CHAIN = (0, 1, 6, 2, 3, 4, 5)
"""chain[k] = abb[ABB_TO_CHAIN[k]]."""

HOME_DEG = {"l": (0.0, -130.0, 30.0, 0.0, 40.0, 0.0, 135.0), "r": (0.0, -130.0, 30.0, 0.0, 40.0, 0.0, -135.0)}
"""yumipy's L_HOME_STATE and R_HOME_STATE, ABB order, degrees."""


def home_chain(arm: str) -> list[float]:
    """An arm's home state in chain order, radians."""
    abb = [math.radians(a) for a in HOME_DEG[arm]]
    return [abb[i] for i in ABB_TO_CHAIN]


# -- the smart gripper --------------------------------------------------------------------------

GRIPPER_MOUNT_Z = 0.007
"""link_7 -> gripper base, rotated pi about z."""
GRIPPER_BASE_SIZE = (0.083, 0.069, 0.0931)
"""x, y, z; the base spans z = 0 to 0.0931 in its frame."""
GRIPPER_BASE_MASS = 0.2
FINGER_ORIGIN_Y = 0.0065
"""The right finger's joint sits at y = -0.0065 of the base, the left one at +0.0065, rotated pi about z."""
FINGER_ORIGIN_Z = 0.0837
FINGER_TRAVEL = 0.025
"""Each finger moves 0 to 25 mm: the opening is 0 to 50 mm."""
FINGER_FORCE = 20.0
"""N per finger (yumipy's MAX_GRIPPER_FORCE)."""
FINGER_VELOCITY = 0.2
FINGER_MASS = 0.01
# The coarse collision finger in its own frame: inner face at x = 0, thickness towards -x.
FINGER_X = (-0.0109, 0.0)
FINGER_Y = (-0.0045, 0.0167)
FINGER_Z = (0.0, 0.0522)
TCP_Z = FINGER_ORIGIN_Z + FINGER_Z[1]
"""The fingertips' centre in the gripper base frame (0.1359; 0.1429 from the flange)."""

REFERENCE_FLANGE_HOME = {"l": (-0.0164, 0.1846, 0.2006), "r": (-0.0159, -0.184, 0.200)}
"""Flange positions at the home states in yumi_body, measured from the URDFs."""
YUMIPY_HOME_POSE = {"l": (0.123, 0.147, 0.124), "r": (-0.0101, -0.1816, 0.1978)}
"""yumipy's L_HOME_POSE and R_HOME_POSE (with its 0.156 m TCP along the flange's z)."""
YUMIPY_TCP = 0.156
