"""The YuMi in a running world: its arms held by position-controlled joint motors, its fingers
closed by force-limited motors and kept symmetric by a gear constraint."""

from __future__ import annotations

import numpy as np

from pipeline.robots.kinematics import pose_from
from pipeline.robots.yumi import tables as T
from pipeline.robots.yumi.description import arm_links, finger_link, tcp_link
from pipeline.sim.world import World


class YumiInWorld:
    def __init__(self, world: World):
        pb, cid, link = world.pb, world.cid, world.link
        self.world = world
        self.joints = {a: [link[n] for n in arm_links(a)] for a in "rl"}
        self.fingers = {a: [link[finger_link(a, "r")], link[finger_link(a, "l")]] for a in "rl"}
        self.tcp = {a: link[tcp_link(a)] for a in "rl"}
        c = world.config
        for a in "rl":
            fr, fl = self.fingers[a]
            gear = pb.createConstraint(world.robot, fr, world.robot, fl, pb.JOINT_GEAR, [1, 0, 0], [0, 0, 0], [0, 0, 0],
                                       physicsClientId=cid)
            pb.changeConstraint(gear, gearRatio=-1, erp=c.gear_erp, maxForce=c.gear_force, physicsClientId=cid)
            for f in (fr, fl):
                pb.changeDynamics(world.robot, f, lateralFriction=c.finger_friction,
                                  spinningFriction=c.finger_spinning_friction, frictionAnchor=True,
                                  contactStiffness=c.finger_stiffness, contactDamping=c.finger_damping,
                                  physicsClientId=cid)
            self.set_arm(a, T.home_chain(a))
            self.set_fingers(a, T.FINGER_TRAVEL)

    @property
    def finger_links(self) -> set[int]:
        return {f for a in "rl" for f in self.fingers[a]}

    def set_arm(self, arm: str, q) -> None:
        """Put the arm at q at rest (kinematically) and hold it there."""
        pb, w = self.world.pb, self.world
        for j, v in zip(self.joints[arm], q):
            pb.resetJointState(w.robot, j, float(v), 0.0, physicsClientId=w.cid)
        self.drive(arm, q)

    def drive(self, arm: str, q, velocity=None) -> None:
        """Command the arm's joint motors towards q (with feed-forward joint velocities)."""
        pb, w = self.world.pb, self.world
        velocity = np.zeros(7) if velocity is None else velocity
        pb.setJointMotorControlArray(w.robot, self.joints[arm], pb.POSITION_CONTROL, targetPositions=list(map(float, q)),
                                     targetVelocities=list(map(float, velocity)), forces=[T.ARM_EFFORT] * 7,
                                     positionGains=[0.3] * 7, velocityGains=[1.0] * 7, physicsClientId=w.cid)

    def set_fingers(self, arm: str, q: float) -> None:
        """Put both fingers at q (0 closed .. 0.025 open) kinematically and hold them there."""
        pb, w = self.world.pb, self.world
        for f in self.fingers[arm]:
            pb.resetJointState(w.robot, f, float(q), 0.0, physicsClientId=w.cid)
        self.close_fingers(arm, q, T.FINGER_FORCE)

    def close_fingers(self, arm: str, target: float = 0.0, force: float = T.FINGER_FORCE,
                      speed: float = 0.05) -> None:
        """Drive both fingers towards `target` with at most `force` newtons each."""
        pb, w = self.world.pb, self.world
        for f in self.fingers[arm]:
            pb.setJointMotorControl2(w.robot, f, pb.POSITION_CONTROL, targetPosition=target, force=force,
                                     maxVelocity=speed, physicsClientId=w.cid)

    def opening(self, arm: str) -> float:
        """Distance between the finger pads, metres."""
        pb, w = self.world.pb, self.world
        return float(sum(s[0] for s in pb.getJointStates(w.robot, self.fingers[arm], physicsClientId=w.cid)))

    def tool_pose(self, arm: str) -> np.ndarray:
        pb, w = self.world.pb, self.world
        s = pb.getLinkState(w.robot, self.tcp[arm], computeForwardKinematics=True, physicsClientId=w.cid)
        return pose_from(s[4], s[5])
