"""A stages-file head shared by the stage tests: a singulated glass bottle from the scene stage,
rendered tiny (only the sensor view's ground truth matters to grasping)."""

BOTTLE_SCENE = """
[pipeline]
name = "t"
device = "cpu"
seed = 0

[stages.scene]
kind = "scene"
layout = "singulated"
objects = [{ shape = "bottle" }]
spp = 1
max_bounces = 6

[stages.scene.cameras]
width = 64
height = 48
elevations = [35]
per_ring = [2]
test_every = 0
"""
