"""Warp kernels for grasp checks: swept-gripper collisions against point clouds and the table."""
