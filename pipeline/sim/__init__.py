"""Grasp execution in pybullet: the world from a scene's ground truth, the YuMi in it, and trials."""
