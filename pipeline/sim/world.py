"""The simulated world of a trial: the table (the plane z = 0), every object of a scene's ground
truth at its recorded pose with its mass and friction, colliding as its convex decomposition,
and the YuMi standing on the table. One pybullet client per world, in DIRECT mode, stepped at a
fixed rate with a fixed solver: the same inputs give the same trajectory.

Settings follow common pybullet grasping practice (VGN, the Panda hand's finger contacts):
240 Hz, 150 solver iterations, friction anchors, stiff and damped finger contacts, and a gear
constraint that keeps the fingers symmetric (pybullet ignores URDF mimic joints).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import trimesh

from pipeline.engine.errors import UserError
from pipeline.engine.params import Fraction, NonNegativeFloat, ParamError, PositiveFloat, Range
from pipeline.scenes.placement import TABLE_FRICTION


@dataclass
class SimConfig:
    time_step: Annotated[float, Range(1e-4, 0.1)] = 1.0 / 240.0
    """Seconds per physics step."""
    solver_iterations: Annotated[int, Range(1, 10_000)] = 150
    """Constraint-solver iterations per step (VGN's 150; with pybullet's default, 50, 8 of the
    default clutter's best 10 grasps held against 9 of 10 at 150)."""
    finger_friction: NonNegativeFloat = 1.0
    """Lateral friction of the finger pads (pybullet multiplies it by the object's)."""
    finger_spinning_friction: NonNegativeFloat = 0.1
    """Spinning friction of the finger pads, resisting the object's rotation about the grip axis."""
    finger_stiffness: PositiveFloat = 30000.0
    """Contact stiffness of the finger pads, N/m."""
    finger_damping: PositiveFloat = 1000.0
    """Contact damping of the finger pads."""
    gear_erp: Fraction = 0.1
    """Error reduction of the finger gear constraint."""
    gear_force: PositiveFloat = 50.0
    """Largest force of the gear constraint, N."""
    robot_base: list[float] = field(default_factory=lambda: [-0.40, 0.0, 0.0])
    """Where yumi_body stands on the table (x, y, z), metres; it faces +x, over the scene."""
    robot_yaw_deg: Annotated[float, Range(-360, 360)] = 0.0
    """Rotation of the robot about z, degrees."""

    def check_params(self) -> None:
        if len(self.robot_base) != 3:
            raise ParamError("robot_base", f"expected an array of 3 numbers (x, y, z), got {len(self.robot_base)}")


@dataclass
class SceneObject:
    name: str
    mesh: trimesh.Trimesh
    """In the object's frame."""
    hulls: Path
    """OBJ of its convex pieces, in the object's frame."""
    pose: np.ndarray
    """(4, 4) object-to-world."""
    mass: float
    friction: float
    transparent: bool = True
    """Glass or clear plastic (scene.json's material kind 'dielectric')."""
    com: np.ndarray | None = None
    """(3,) centre of mass in the object's frame; derived from the mesh when not given."""
    _tree: object = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.com is None:
            from pipeline.scenes.placement import centre_of_mass

            self.com = centre_of_mass(self.mesh)

    def world_mesh(self) -> trimesh.Trimesh:
        return self.mesh.copy().apply_transform(self.pose)

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """(n,) distance of world points to the object's surface at its pose, to about a
        millimetre (its vertices and 20 000 seeded surface samples, in a k-d tree made once)."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            samples, _ = trimesh.sample.sample_surface(self.mesh, 20000, seed=0)
            self._tree = cKDTree(np.concatenate([self.mesh.vertices, samples]))
        local = (np.asarray(points, np.float64).reshape(-1, 3) - self.pose[:3, 3]) @ self.pose[:3, :3]
        return self._tree.query(local)[0]


def robot_base_pose(config: SimConfig) -> np.ndarray:
    yaw = np.radians(config.robot_yaw_deg)
    base = np.eye(4)
    base[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    base[:3, 3] = config.robot_base
    return base


def load_scene(gt: Path, decompose_into: Path) -> tuple[list[SceneObject], float]:
    """The objects of gt/scene.json and the table's friction. Objects without a `collision`
    file (scenes from before it was written) are decomposed into `decompose_into`."""
    from pipeline.sim.hulls import write_convex_hulls

    path = Path(gt) / "scene.json"
    if not path.is_file():
        raise UserError(f"execute: {path} not found: the scene input must hold the ground truth (gt/scene.json)")
    try:
        doc = json.loads(path.read_text())
        records = doc["objects"]
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"execute: {path} is not a scene description ({e.__class__.__name__}: {e})") from None
    objects = []
    for k, r in enumerate(records):
        try:
            mesh = trimesh.load(Path(gt) / r["mesh"], force="mesh", process=False)
            pose = np.asarray(r["pose"], np.float64).reshape(4, 4)
            mass = float(r["mass"])
        except (KeyError, ValueError, TypeError, OSError) as e:
            raise UserError(f"execute: {path}: objects[{k}] is incomplete or its mesh unreadable "
                            f"({e.__class__.__name__}: {e})") from None
        if mass <= 0:
            raise UserError(f"execute: {path}: objects[{k}] ({r.get('name')}) has mass {mass}; it must be positive")
        hulls = Path(gt) / r["collision"] if r.get("collision") else None
        if hulls is None or not hulls.is_file():
            hulls = write_convex_hulls(Path(decompose_into) / f"{r['name']}.obj", mesh)
        objects.append(SceneObject(r["name"], mesh, hulls, pose, mass, float(r.get("friction", 0.6)),
                                   r.get("material", {}).get("kind", "dielectric") == "dielectric"))
    return objects, float(doc.get("table", {}).get("friction", TABLE_FRICTION))


class World:
    """One pybullet world: the table plane, the objects and the robot (from its URDF file)."""

    def __init__(self, objects: list[SceneObject], table_friction: float, urdf: Path, config: SimConfig):
        import pybullet as pb

        from pipeline.robots.kinematics import matrix_to_quat
        from pipeline.scenes.placement import ROLLING_FRICTION, SPINNING_FRICTION

        self.pb = pb
        self.config = config
        self.time = 0.0
        self.cid = cid = pb.connect(pb.DIRECT)
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        pb.setPhysicsEngineParameter(fixedTimeStep=config.time_step, numSolverIterations=config.solver_iterations,
                                     deterministicOverlappingPairs=1, physicsClientId=cid)
        self.table = pb.createMultiBody(0, pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid),
                                        physicsClientId=cid)
        pb.changeDynamics(self.table, -1, lateralFriction=table_friction, physicsClientId=cid)
        self.objects = objects
        self.bodies = []
        for o in objects:
            # The body frame sits at the centre of mass, so that pybullet's base pose is the COM's.
            shape = pb.createCollisionShape(pb.GEOM_MESH, fileName=str(o.hulls), collisionFramePosition=(-o.com).tolist(),
                                            physicsClientId=cid)
            pos = o.pose[:3, :3] @ o.com + o.pose[:3, 3]
            body = pb.createMultiBody(o.mass, shape, basePosition=pos.tolist(),
                                      baseOrientation=matrix_to_quat(o.pose[:3, :3]), physicsClientId=cid)
            pb.changeDynamics(body, -1, lateralFriction=o.friction, rollingFriction=ROLLING_FRICTION,
                              spinningFriction=SPINNING_FRICTION, physicsClientId=cid)
            self.bodies.append(body)
        base = robot_base_pose(config)
        self.robot = pb.loadURDF(str(urdf), base[:3, 3].tolist(), matrix_to_quat(base[:3, :3]), useFixedBase=True,
                                 physicsClientId=cid)
        self.link = {pb.getJointInfo(self.robot, j, physicsClientId=cid)[12].decode(): j
                     for j in range(pb.getNumJoints(self.robot, physicsClientId=cid))}

    def close(self) -> None:
        if self.cid is not None:
            self.pb.disconnect(physicsClientId=self.cid)
            self.cid = None

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.pb.stepSimulation(physicsClientId=self.cid)
            self.time += self.config.time_step

    def object_pose(self, k: int) -> np.ndarray:
        """(4, 4) object-to-world of object k now."""
        from pipeline.robots.kinematics import pose_from

        pose = pose_from(*self.pb.getBasePositionAndOrientation(self.bodies[k], physicsClientId=self.cid))
        pose[:3, 3] -= pose[:3, :3] @ self.objects[k].com
        return pose

    def com_height(self, k: int) -> float:
        return float(self.pb.getBasePositionAndOrientation(self.bodies[k], physicsClientId=self.cid)[0][2])

    def robot_contacts(self) -> list[tuple[int, int]]:
        """(robot link, other body) of every contact of the robot now (after a step)."""
        return [(c[3], c[2]) for c in self.pb.getContactPoints(bodyA=self.robot, physicsClientId=self.cid)]

    def contact_count(self, link: int, body: int) -> int:
        """Contact points between one robot link and a body now."""
        return len(self.pb.getContactPoints(bodyA=self.robot, bodyB=body, linkIndexA=link, physicsClientId=self.cid))


def write_scene(gt: Path, objects: list[tuple[str, trimesh.Trimesh, np.ndarray, float]], friction: float = 0.6,
                table_friction: float = TABLE_FRICTION) -> Path:
    """A ground-truth folder (scene.json, meshes/, collision/) in the scene stage's format, for
    objects given as (name, mesh in its own frame, pose (4, 4) object-to-world, mass in kg):
    a world for trials without rendering a scene (tests, benchmarks, a user's own objects)."""
    from pipeline.sim.hulls import write_convex_hulls

    gt = Path(gt)
    (gt / "meshes").mkdir(parents=True, exist_ok=True)
    records = []
    for k, (name, mesh, pose, mass) in enumerate(objects):
        mesh.export(gt / "meshes" / f"{name}.obj")
        write_convex_hulls(gt / "collision" / f"{name}.obj", mesh)
        records.append({"id": k + 1, "name": name, "mesh": f"meshes/{name}.obj", "collision": f"collision/{name}.obj",
                        "pose": np.asarray(pose, np.float64).tolist(), "mass": float(mass), "friction": friction,
                        "material": {"kind": "dielectric", "ior": 1.45}})
    doc = {"objects": records, "table": {"plane": "z = 0", "friction": table_friction}}
    (gt / "scene.json").write_text(json.dumps(doc, indent=1))
    return gt / "scene.json"
