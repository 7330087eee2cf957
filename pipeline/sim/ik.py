"""Inverse kinematics of the YuMi's arms: pybullet's damped least squares, run in a client of its
own (so that solving never disturbs a running simulation), iterated from the seed and from seeded
random restarts; every answer is held to the joint limits and checked by our own forward
kinematics.

pybullet's null-space variant (lowerLimits/upperLimits/restPoses) pulls towards the rest pose and
stops 5 mm short of most targets (0 of 50 random reachable poses within 2 mm); the plain solver
with a small joint damping reaches 44 of 50 from the home state alone, to micrometres, so limits
are enforced here by rejecting and restarting instead."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np

from pipeline.calibration.rigid import rotation_error_deg
from pipeline.engine.params import PositiveFloat, Range
from pipeline.robots.kinematics import matrix_to_quat
from pipeline.robots.yumi import arm as yumi_arm
from pipeline.robots.yumi import tables as T
from pipeline.robots.yumi.description import arm_links, tcp_link


@dataclass
class IkConfig:
    position_tolerance: PositiveFloat = 0.002
    """Largest accepted distance of the tool centre point from its target, metres (by FK)."""
    angle_tolerance_deg: Annotated[float, Range(0, 180, lo_open=True)] = 2.0
    """Largest accepted rotation of the tool frame from its target, degrees (by FK)."""
    restarts: Annotated[int, Range(0, 1000)] = 8
    """Random restarts (seeded) when the seed state does not converge."""
    refinements: Annotated[int, Range(1, 1000)] = 12
    """Calls of pybullet's solver per start, each from the previous answer."""
    damping: PositiveFloat = 1e-3
    """Joint damping of the least-squares step (pybullet's default, 0.1, stops millimetres short)."""


@dataclass
class IkSolution:
    q: np.ndarray
    """(7,) joint angles in chain order."""
    position_error: float
    angle_error_deg: float
    ok: bool


def _wrap_into(q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Each angle moved by whole turns into [lo, hi] where that is possible."""
    q = q.copy()
    for k in range(len(q)):
        for turn in (0.0, -2 * np.pi, 2 * np.pi):
            if lo[k] <= q[k] + turn <= hi[k]:
                q[k] += turn
                break
    return q


class IkSolver:
    """pybullet's IK for one robot placement; targets are tool poses (4, 4) in the world."""

    def __init__(self, urdf: Path, base: np.ndarray, config: IkConfig | None = None):
        import pybullet as pb

        self.pb = pb
        self.config = config or IkConfig()
        self.base = np.asarray(base, np.float64)
        self.cid = pb.connect(pb.DIRECT)
        self.body = pb.loadURDF(str(urdf), self.base[:3, 3].tolist(), matrix_to_quat(self.base[:3, :3]),
                                useFixedBase=True, physicsClientId=self.cid)
        names = {pb.getJointInfo(self.body, j, physicsClientId=self.cid)[12].decode(): j
                 for j in range(pb.getNumJoints(self.body, physicsClientId=self.cid))}
        self.movable = [j for j in range(pb.getNumJoints(self.body, physicsClientId=self.cid))
                        if pb.getJointInfo(self.body, j, physicsClientId=self.cid)[2] != pb.JOINT_FIXED]
        info = [pb.getJointInfo(self.body, j, physicsClientId=self.cid) for j in self.movable]
        self.lower = np.array([i[8] for i in info])
        self.upper = np.array([i[9] for i in info])
        self.joints = {a: [names[n] for n in arm_links(a)] for a in yumi_arm.ARMS}
        self.tcp = {a: names[tcp_link(a)] for a in yumi_arm.ARMS}
        # Each arm's joints among pybullet's movable ones, and their limits.
        self.index = {a: [self.movable.index(j) for j in self.joints[a]] for a in yumi_arm.ARMS}
        self.limits = {a: (self.lower[self.index[a]], self.upper[self.index[a]]) for a in yumi_arm.ARMS}

    def close(self) -> None:
        if self.cid is not None:
            self.pb.disconnect(physicsClientId=self.cid)
            self.cid = None

    def tool_pose(self, arm: str, q) -> np.ndarray:
        """The tool frame (4, 4) in the world by our FK."""
        return self.base @ yumi_arm.tcp_pose(arm, q)

    def check(self, arm: str, q, target: np.ndarray) -> IkSolution:
        pose = self.tool_pose(arm, q)
        pos = float(np.linalg.norm(pose[:3, 3] - target[:3, 3]))
        ang = rotation_error_deg(pose[:3, :3], target[:3, :3])
        lo, hi = self.limits[arm]
        within = bool(np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9))
        c = self.config
        return IkSolution(np.asarray(q, np.float64), pos, ang,
                          within and pos <= c.position_tolerance and ang <= c.angle_tolerance_deg)

    def solve(self, arm: str, target: np.ndarray, seed_q=None, rng: np.random.Generator | None = None) -> IkSolution:
        """Joint angles putting `arm`'s tool frame at `target` (4, 4, world); starts from seed_q
        (default: home), then from random states within the limits."""
        pb, cid = self.pb, self.cid
        idx = self.index[arm]
        lo, hi = self.limits[arm]
        starts = [np.asarray(seed_q if seed_q is not None else T.home_chain(arm), np.float64)]
        rng = rng or np.random.default_rng(0)
        starts += [lo + (hi - lo) * rng.random(7) for _ in range(self.config.restarts)]
        pos, quat = target[:3, 3].tolist(), matrix_to_quat(target[:3, :3])
        best = None
        for start in starts:
            q = start
            for _ in range(self.config.refinements):
                for j, v in zip(self.joints[arm], q):
                    pb.resetJointState(self.body, j, float(v), physicsClientId=cid)
                full = pb.calculateInverseKinematics(
                    self.body, self.tcp[arm], pos, quat, jointDamping=[self.config.damping] * len(self.movable),
                    maxNumIterations=100, residualThreshold=1e-7, physicsClientId=cid)
                q = _wrap_into(np.asarray(full)[idx], lo, hi)
                sol = self.check(arm, q, target)
                if sol.ok:
                    return sol
                if sol.position_error < 1e-4 and sol.angle_error_deg < 0.05:
                    break  # converged, but outside the limits: restart elsewhere
            if best is None or sol.position_error + 0.001 * sol.angle_error_deg < \
                    best.position_error + 0.001 * best.angle_error_deg:
                best = sol
        return best
