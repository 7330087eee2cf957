"""The pile between grasps: which objects are still on the table and where physics left them.

Each trial runs in a world built from the pile as it is (pipeline/sim/trial.py); when it ends,
`after_trial` takes that world as the trial left it: a lifted object is taken away, the robot is
taken out of the world (whatever it still held falls back), the rest settle, and their poses
become the pile's. An object that ends off the workspace (the board, VGN's workspace) is taken
away too, and counted as lost, not cleared.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.scenes.recorded import RecordedScene
from pipeline.sim.world import SceneObject

SETTLE_SECONDS = 1.0
"""Simulated seconds the pile settles after the robot is taken out of the world."""


@dataclass
class Pile:
    scene: RecordedScene
    poses: dict[str, np.ndarray]
    """Object-to-world pose of each object still on the table, by name."""
    workspace: float
    """Half the side of the square workspace about the table's centre, metres."""
    lost: list[str] = field(default_factory=list)
    """Objects that ended off the workspace, in the order they left it."""

    @staticmethod
    def of(scene: RecordedScene, workspace: float) -> Pile:
        return Pile(scene, {o.name: o.pose.copy() for o in scene.objects}, workspace)

    @property
    def names(self) -> list[str]:
        return [o.name for o in self.scene.objects if o.name in self.poses]

    def placed(self) -> list:
        """The objects on the table now, as the renderer takes them."""
        return self.scene.moved(self.poses)

    def sim_objects(self) -> list[SceneObject]:
        """The objects on the table now, as a trial's world takes them."""
        out = []
        for o, hulls, friction in zip(self.scene.objects, self.scene.collision, self.scene.frictions):
            if o.name in self.poses:
                out.append(SceneObject(o.name, o.mesh, hulls, self.poses[o.name], o.mass, friction,
                                       o.material.kind == "dielectric"))
        return out

    def after_trial(self, objects: list[SceneObject], world, result) -> str | None:
        """Take the trial's world as it ended (`objects` as it was built with): the lifted object
        away, the robot out, the rest settled. Returns the name of the object taken away by the
        grasp, if one was."""
        pb, cid = world.pb, world.cid
        removed = result.held if result.outcome == "lifted" else None
        for k, o in enumerate(objects):
            if o.name == removed:
                pb.removeBody(world.bodies[k], physicsClientId=cid)
        pb.removeBody(world.robot, physicsClientId=cid)
        world.step(round(SETTLE_SECONDS / world.config.time_step))
        poses = {}
        for k, o in enumerate(objects):
            if o.name == removed:
                continue
            pose = world.object_pose(k)
            centre = pose[:3, :3] @ o.com + pose[:3, 3]
            if np.max(np.abs(centre[:2])) > self.workspace or centre[2] < -0.05:
                self.lost.append(o.name)
                continue
            poses[o.name] = pose
        self.poses = poses
        return removed
