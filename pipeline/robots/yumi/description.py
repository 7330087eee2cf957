"""The YuMi as data: links with primitive shapes and joints, built from the tables. The URDF
(urdf.py) and the Rerun view of the robot are both written from this one description.

Collision shapes are primitives: the body a box, each arm link a cylinder from its joint to the
next one, the gripper base and fingers boxes of the measured sizes. A fixed `yumi_tcp_{r,l}`
link marks the fingertips' centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.robots.yumi import tables as T

GREY = (190, 190, 200, 255)
DARK = (60, 60, 70, 255)


@dataclass(frozen=True)
class Shape:
    kind: str
    """'box' (size = full x, y, z extents) or 'cylinder' (size = radius, length; along z)."""
    size: tuple[float, ...]
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    """The shape's frame in its link's frame."""
    color: tuple[int, int, int, int] = GREY


@dataclass(frozen=True)
class Link:
    name: str
    mass: float
    inertia: float
    """Diagonal placeholder (pybullet recomputes inertia from the collision shapes)."""
    shapes: tuple[Shape, ...] = ()


@dataclass(frozen=True)
class Joint:
    name: str
    kind: str
    """'revolute', 'prismatic' or 'fixed'."""
    parent: str
    child: str
    xyz: tuple[float, ...]
    rpy: tuple[float, ...]
    axis: tuple[float, float, float] | None = None
    limit: tuple[float, float, float, float] | None = None
    """lower, upper, effort, velocity."""
    damping: float = 0.0


@dataclass
class Robot:
    links: list[Link] = field(default_factory=list)
    joints: list[Joint] = field(default_factory=list)


def _rpy_aligning_z(v: np.ndarray) -> tuple[float, float, float]:
    """rpy of a frame whose z axis points along v: Rz(phi) Ry(theta)."""
    v = v / np.linalg.norm(v)
    return 0.0, math.acos(max(-1.0, min(1.0, float(v[2])))), math.atan2(float(v[1]), float(v[0]))


def _tuple(v) -> tuple[float, ...]:
    return tuple(float(x) for x in v)


def _add_arm(robot: Robot, arm: str) -> None:
    from pipeline.robots.yumi.arm import joint_origins

    origins = joint_origins(arm)
    parent = "yumi_body"
    for k, row in enumerate(T.ARM):
        link = f"yumi_link_{k + 1}_{arm}"
        if k + 1 < len(T.ARM):
            seg = origins[k + 1][:3, 3]  # the next joint, in this link's frame
            shape = Shape("cylinder", (row.radius, float(np.linalg.norm(seg))), _tuple(seg / 2), _rpy_aligning_z(seg))
        else:  # the flange
            shape = Shape("cylinder", (row.radius, T.GRIPPER_MOUNT_Z), (0.0, 0.0, T.GRIPPER_MOUNT_Z / 2), (0.0, 0.0, 0.0))
        robot.links.append(Link(link, T.LINK_MASS, 0.1, (shape,)))
        xyz, rpy = T.MOUNTS[arm] if k == 0 else (row.xyz, row.rpy)
        robot.joints.append(Joint(f"{row.name}_{arm}", "revolute", parent, link, xyz, rpy, (0.0, 0.0, 1.0),
                                  (row.lower, row.upper, T.ARM_EFFORT, row.velocity), T.JOINT_DAMPING))
        parent = link
    base = f"gripper_{arm}_base"
    bx, by, bz = T.GRIPPER_BASE_SIZE
    robot.links.append(Link(base, T.GRIPPER_BASE_MASS, 1e-4, (Shape("box", (bx, by, bz), (0.0, 0.0, bz / 2), (0.0, 0.0, 0.0), DARK),)))
    robot.joints.append(Joint(f"yumi_link_7_{arm}_joint", "fixed", parent, base, (0.0, 0.0, T.GRIPPER_MOUNT_Z), (0.0, 0.0, math.pi)))
    (x0, x1), (y0, y1), (z0, z1) = T.FINGER_X, T.FINGER_Y, T.FINGER_Z
    finger = Shape("box", (x1 - x0, y1 - y0, z1 - z0), ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2), (0.0, 0.0, 0.0))
    for side, y, yaw in (("r", -T.FINGER_ORIGIN_Y, 0.0), ("l", T.FINGER_ORIGIN_Y, math.pi)):
        link = finger_link(arm, side)
        robot.links.append(Link(link, T.FINGER_MASS, 1e-6, (finger,)))
        robot.joints.append(Joint(f"gripper_{arm}_joint" + ("" if side == "r" else "_m"), "prismatic", base, link,
                                  (0.0, y, T.FINGER_ORIGIN_Z), (0.0, 0.0, yaw), (-1.0, 0.0, 0.0),
                                  (0.0, T.FINGER_TRAVEL, T.FINGER_FORCE, T.FINGER_VELOCITY)))
    robot.links.append(Link(tcp_link(arm), 1e-5, 1e-9))
    robot.joints.append(Joint(f"yumi_tcp_{arm}_joint", "fixed", base, tcp_link(arm), (0.0, 0.0, T.TCP_Z), (0.0, 0.0, 0.0)))


def arm_links(arm: str) -> list[str]:
    return [f"yumi_link_{k + 1}_{arm}" for k in range(len(T.ARM))]


def finger_link(arm: str, side: str) -> str:
    return f"gripper_{arm}_finger_{side}"


def tcp_link(arm: str) -> str:
    return f"yumi_tcp_{arm}"


def yumi() -> Robot:
    """The whole robot; the root link is yumi_body (z up, standing on the table)."""
    robot = Robot([Link("yumi_body", T.BODY_MASS, 0.5, (Shape("box", T.BODY_SIZE, T.BODY_CENTRE, (0.0, 0.0, 0.0)),))])
    _add_arm(robot, "r")
    _add_arm(robot, "l")
    return robot
