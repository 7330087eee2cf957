"""The project's YuMi description against the reference numbers: forward kinematics of the home
states, the generated URDF as pybullet reads it, and inverse kinematics checked by FK."""

import numpy as np
import pytest

from pipeline.robots.yumi import arm
from pipeline.robots.yumi import tables as T
from pipeline.robots.yumi.urdf import write_urdf


def test_home_states_put_each_flange_at_the_reference_pose():
    for side in ("l", "r"):
        flange = arm.flange_pose(side, T.home_chain(side))
        assert np.linalg.norm(flange[:3, 3] - T.REFERENCE_FLANGE_HOME[side]) < 0.01, side
    # yumipy's left home pose is the flange plus its 0.156 m tool along the flange's z axis.
    left = arm.flange_pose("l", T.home_chain("l"))
    assert np.linalg.norm(left[:3, 3] + T.YUMIPY_TCP * left[:3, 2] - T.YUMIPY_HOME_POSE["l"]) < 0.01
    # All joints at zero: the arm stretched forward, flange at (0.5646, +-0.001, 0.4174).
    for side in ("l", "r"):
        assert np.linalg.norm(arm.flange_pose(side, np.zeros(7))[:3, 3] - [0.5646, 0.0, 0.4174]) < 0.003


def test_urdf_in_pybullet_matches_our_forward_kinematics(tmp_path):
    import pybullet as pb

    urdf = write_urdf(tmp_path / "yumi.urdf")
    cid = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(urdf), useFixedBase=True, physicsClientId=cid)
        joints = {pb.getJointInfo(body, j, physicsClientId=cid)[12].decode(): pb.getJointInfo(body, j, physicsClientId=cid)
                  for j in range(pb.getNumJoints(body, physicsClientId=cid))}
        rng = np.random.default_rng(0)
        for side in ("l", "r"):
            idx = [joints[f"yumi_link_{k + 1}_{side}"][0] for k in range(7)]
            lo = np.array([joints[f"yumi_link_{k + 1}_{side}"][8] for k in range(7)])
            hi = np.array([joints[f"yumi_link_{k + 1}_{side}"][9] for k in range(7)])
            assert np.allclose(lo, [j.lower for j in T.ARM]) and np.allclose(hi, [j.upper for j in T.ARM])
            for _ in range(5):
                q = lo + (hi - lo) * rng.random(7)
                for j, v in zip(idx, q):
                    pb.resetJointState(body, j, v, physicsClientId=cid)
                tcp = pb.getLinkState(body, joints[f"yumi_tcp_{side}"][0], computeForwardKinematics=True,
                                      physicsClientId=cid)
                assert np.allclose(tcp[4], arm.tcp_pose(side, q)[:3, 3], atol=1e-5)
            # Two prismatic fingers of 0 to 25 mm each.
            for finger in ("r", "l"):
                info = joints[f"gripper_{side}_finger_{finger}"]
                assert info[2] == pb.JOINT_PRISMATIC and (info[8], info[9]) == (0.0, 0.025) and info[10] == 20
    finally:
        pb.disconnect(physicsClientId=cid)


def test_inverse_kinematics_reaches_poses_the_arm_can_reach(tmp_path):
    from pipeline.sim.ik import IkSolver

    base = np.eye(4)
    base[0, 3] = -0.4
    ik = IkSolver(write_urdf(tmp_path / "yumi.urdf"), base)
    try:
        rng = np.random.default_rng(1)
        lo, hi = np.array([j.lower for j in T.ARM]), np.array([j.upper for j in T.ARM])
        for _ in range(10):
            target = ik.tool_pose("r", lo + (hi - lo) * rng.random(7))
            sol = ik.solve("r", target, rng=rng)
            assert sol.ok and sol.position_error < 0.002 and sol.angle_error_deg < 2.0
            assert np.all(sol.q >= lo) and np.all(sol.q <= hi)
            assert np.allclose(ik.tool_pose("r", sol.q)[:3, 3], target[:3, 3], atol=0.002)
        far = np.eye(4)
        far[:3, 3] = [1.5, 0.0, 0.05]
        assert not ik.solve("l", far, rng=rng).ok
    finally:
        ik.close()


def test_bad_arm_name_is_refused():
    with pytest.raises(ValueError, match="arm must be"):
        arm.flange_pose("x", np.zeros(7))
