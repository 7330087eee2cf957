"""Grasp trials replayed in Rerun: a trial's recorder keeps the robot's links' and the objects'
poses over simulated time, and the viewer draws the robot, the objects and the planned grasp and
plays each trial's frames, one trial after another on the `sim_time` timeline."""

from __future__ import annotations

import numpy as np


class TrialFrames:
    """A trial's recorder (called with world, robot, seconds into the trial): the robot's links'
    poses under world/robot (which holds the base pose) and the objects' poses, kept for
    `TrialViewer.show`. Plain arrays, so that a trial process can send them back."""

    def __init__(self, objects, base_inv: np.ndarray):
        from pipeline.robots.yumi.description import yumi

        self.names = [link.name for link in yumi().links[1:]]
        self.base_inv = base_inv
        self.times: list[float] = []
        self.frames = {f"world/robot/links/{nm}": [] for nm in self.names}
        self.frames.update({f"world/objects/{o.name}": [] for o in objects})
        self.object_paths = [f"world/objects/{o.name}" for o in objects]

    def __call__(self, world, robot, seconds: float) -> None:
        from pipeline.robots.kinematics import pose_from

        states = world.pb.getLinkStates(world.robot, [world.link[nm] for nm in self.names],
                                        computeForwardKinematics=True, physicsClientId=world.cid)
        for nm, s in zip(self.names, states):
            self.frames[f"world/robot/links/{nm}"].append(self.base_inv @ pose_from(s[4], s[5]))
        for k, path in enumerate(self.object_paths):
            self.frames[path].append(world.object_pose(k))
        self.times.append(seconds)



class TrialViewer:
    """Trials in Rerun: the robot's links and the objects as shapes whose poses change over
    simulated time; trial n starts where trial n - 1 ended on the `sim_time` timeline."""

    def __init__(self, ctx, objects, base: np.ndarray):
        from pipeline.robots.kinematics import matrix_to_quat
        from pipeline.robots.yumi.description import yumi

        self.log = ctx.log
        self.offset = 0.0
        log = self.log
        for o in objects:
            log.mesh(f"world/objects/{o.name}", o.mesh.vertices, o.mesh.faces,
                     (170, 210, 255, 120) if o.transparent else (200, 120, 90, 255))
            log.pose(f"world/objects/{o.name}", o.pose[:3, 3], matrix_to_quat(o.pose[:3, :3]), static=False)
        log.boxes("world/table", np.array([[0.0, 0.0, -0.01]]), np.array([[0.4, 0.4, 0.01]]),
                  np.array([[0.0, 0.0, 0.0, 1.0]]), np.array([[150, 130, 110, 255]]), static=True)
        log.pose("world/robot", base[:3, 3], matrix_to_quat(base[:3, :3]), static=True)
        for link in yumi().links:
            self._shapes(f"world/robot/links/{link.name}", link.shapes)

    def _shapes(self, path: str, shapes) -> None:
        from scipy.spatial.transform import Rotation

        boxes = [s for s in shapes if s.kind == "box"]
        cyls = [s for s in shapes if s.kind == "cylinder"]
        quat = lambda s: Rotation.from_euler("xyz", s.rpy).as_quat()
        if boxes:
            self.log.boxes(f"{path}/boxes", np.array([s.xyz for s in boxes]), np.array([s.size for s in boxes]) / 2,
                           np.array([quat(s) for s in boxes]), np.array([s.color for s in boxes]), static=True)
        if cyls:
            self.log.cylinders(f"{path}/cylinders", np.array([s.xyz for s in cyls]), np.array([s.size[1] for s in cyls]),
                               np.array([s.size[0] for s in cyls]), np.array([quat(s) for s in cyls]),
                               np.array([s.color for s in cyls]), static=True)

    def show(self, n: int, method: str, g: dict, grasp, result, frames: TrialFrames | None) -> None:
        """Trial n in Rerun: the planned grasp, the robot and objects over its simulated time
        (one batch per entity), and its outcome; trial n starts where trial n - 1 ended."""
        from scipy.spatial.transform import Rotation

        from pipeline.grasp.collision import gripper_boxes
        from pipeline.robots.kinematics import matrix_to_quat
        from pipeline.robots.yumi import tables as T

        log = self.log
        log.set_time("trial", n)
        log.set_time("sim_time", self.offset)
        opening = 2 * T.FINGER_TRAVEL if grasp.opening is None else grasp.opening  # as on the approach
        boxes, halves = gripper_boxes(grasp.centre[None], grasp.closing[None], grasp.approach[None], opening)
        rot = matrix_to_quat(grasp.tool_pose()[:3, :3])
        log.boxes("world/planned_grasp", boxes.reshape(-1, 3), halves, np.tile(rot, (3, 1)),
                  np.tile([[90, 220, 90, 110]], (3, 1)))
        times = frames.times if frames else []
        if times:
            seconds = self.offset + np.asarray(times)
            trial = np.full(len(seconds), n)
            for path, poses in frames.frames.items():
                poses = np.asarray(poses)
                log.poses_over_time(path, "sim_time", seconds, poses[:, :3, 3],
                                    Rotation.from_matrix(poses[:, :3, :3]).as_quat(), {"trial": trial})
        log.text("trials", f"trial {n} ({method}, grasp {g.get('rank')}): {result.outcome}"
                 f"{' - ' + result.detail if result.detail else ''}; lift {result.lift_height * 100:.1f} cm",
                 level="INFO" if result.outcome == "lifted" else "WARN")
        self.offset += (times[-1] if times else 0.0) + 0.5
