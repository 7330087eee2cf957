"""Objects dropped onto the table in pybullet, to stable resting poses.

Each object collides as its convex decomposition when one is given (the pieces the execute
stage's physics uses, so that a clutter resting on itself stays at rest there), else as its
convex hull. Singulated objects fall apart from each other; a clutter falls together into a
small area. The layouts of VGN's clutter-removal benchmark (Breyer et al., CoRL 2020) as well: a
`pile` falls together in random orientations, a `packed` layout stands upright side by side.
Everything is seeded, and pybullet in DIRECT mode is deterministic, so the same seed gives the
same poses.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

TIME_STEP = 1.0 / 240.0
TABLE_FRICTION = 0.6
MAX_PENETRATION = 0.002
"""Objects that end a drop overlapping deeper than this (metres) are dropped again."""
PACKED_GAP = 0.004
"""Metres between the footprints of neighbours in a packed layout."""
LAYOUTS = ("singulated", "clutter", "pile", "packed")
ROLLING_FRICTION = 0.003
"""Stops bottles on their side from rolling off the board (here and in the execute stage)."""
SPINNING_FRICTION = 0.003


def _quat_to_matrix(q) -> np.ndarray:
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def centre_of_mass(mesh: trimesh.Trimesh) -> np.ndarray:
    """(3,) in the mesh's frame: of the solid when it is closed, else of its convex hull (here
    and in the execute stage's world, so that both simulate the same body)."""
    return np.asarray(mesh.center_mass if mesh.is_volume else mesh.convex_hull.centroid, np.float64)


def _random_quat(rng: np.random.Generator) -> np.ndarray:
    u1, u2, u3 = rng.random(3)
    return np.array([math.sqrt(1 - u1) * math.sin(2 * math.pi * u2), math.sqrt(1 - u1) * math.cos(2 * math.pi * u2),
                     math.sqrt(u1) * math.sin(2 * math.pi * u3), math.sqrt(u1) * math.cos(2 * math.pi * u3)])


def drop(meshes: list[trimesh.Trimesh], masses: list[float], rng: np.random.Generator, layout: str = "singulated",
         upright: list[bool] | None = None, spacing: float = 0.14, clutter_radius: float = 0.08,
         keep_within: float = 0.2, attempts: int = 10, frictions: list[float] | None = None,
         collision_files: list | None = None, **kw) -> list[np.ndarray]:
    """Poses of the objects at rest; a clutter is dropped again (up to `attempts` times) until
    every object stays within `keep_within` of the centre (the board's work area), else the
    tightest attempt is kept. `frictions`: each object's coefficient (default 0.6);
    `collision_files`: each object's convex pieces (OBJ, one group per piece, object frame)."""
    frictions = frictions or [0.6] * len(meshes)
    best: list[np.ndarray] = []
    best_score = (math.inf, math.inf)
    if layout not in LAYOUTS:
        raise ValueError(f"layout {layout!r}: expected one of {', '.join(LAYOUTS)}")
    for _ in range(attempts if layout in ("clutter", "pile", "packed") else 1):
        poses, penetration = _drop_once(meshes, masses, rng, layout, upright, spacing, clutter_radius, frictions,
                                        collision_files, **kw)
        reach = max(_reach(m, p) for m, p in zip(meshes, poses))
        stuck = penetration > MAX_PENETRATION  # objects caught inside each other: not at rest
        if (stuck, reach) < best_score:
            best, best_score = poses, (stuck, reach)
        if not stuck and reach <= keep_within:
            break
    return best


def _packed_spot(footprint: float, placed: list, radius: float, rng: np.random.Generator,
                 tries: int = 200) -> np.ndarray:
    """A random (x, y) within `radius` of the centre where a footprint of this radius keeps
    PACKED_GAP from every one `placed` ((xy, radius) each); the radius grows by a tenth after
    every `tries` misses, so that a spot is always found."""
    while True:
        for _ in range(tries):
            r = max(radius - footprint, 0.0) * math.sqrt(rng.random())
            a = 2 * math.pi * rng.random()
            xy = np.array([r * math.cos(a), r * math.sin(a)])
            if all(np.linalg.norm(xy - o) >= footprint + f + PACKED_GAP for o, f in placed):
                return xy
        radius *= 1.1


def _deepest_penetration(pb, cid: int, bodies: list[int]) -> float:
    """How far (metres) the deepest pair of objects overlaps."""
    deepest = 0.0
    for i, a in enumerate(bodies):
        for b in bodies[i + 1:]:
            for c in pb.getClosestPoints(a, b, 0.0, physicsClientId=cid):
                deepest = max(deepest, -c[8])
    return deepest


def _reach(mesh: trimesh.Trimesh, pose: np.ndarray) -> float:
    """How far from the z axis the posed object reaches."""
    v = mesh.vertices @ pose[:3, :3].T + pose[:3, 3]
    return float(np.max(np.linalg.norm(v[:, :2], axis=1)))


def _drop_once(meshes: list[trimesh.Trimesh], masses: list[float], rng: np.random.Generator, layout: str,
               upright: list[bool] | None, spacing: float, clutter_radius: float, frictions: list[float],
               collision_files: list | None, settle_seconds: float = 4.0) -> tuple[list[np.ndarray], float]:
    """Object-to-world poses (4x4) where the objects come to rest on the table z = 0, and how
    deep (metres) the deepest pair of them overlaps there.

    layout 'singulated': objects on a ring `spacing` apart (one object: at the centre), each
    dropped from just above the table with a random yaw, upright or in a random orientation.
    layout 'clutter': all dropped from staggered heights, random orientations, within
    `clutter_radius` of the centre. layout 'pile': as 'clutter', every object in a random
    orientation. layout 'packed': every object upright with a random yaw, at a random spot within
    `clutter_radius` (grown where they do not fit) whose footprint keeps PACKED_GAP from the
    others', dropped from just above the table.
    """
    import pybullet as pb

    upright = upright or [True] * len(meshes)
    cid = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=cid)
        pb.setTimeStep(TIME_STEP, physicsClientId=cid)
        pb.setPhysicsEngineParameter(numSolverIterations=100, deterministicOverlappingPairs=1, physicsClientId=cid)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid)
        table = pb.createMultiBody(0, plane, physicsClientId=cid)
        pb.changeDynamics(table, -1, lateralFriction=TABLE_FRICTION, physicsClientId=cid)
        n = len(meshes)
        bodies, coms, spawned, placed = [], [], [], []
        for k, (mesh, mass) in enumerate(zip(meshes, masses)):
            hull = mesh.convex_hull
            com = centre_of_mass(mesh)
            if collision_files:
                shape = pb.createCollisionShape(pb.GEOM_MESH, fileName=str(collision_files[k]),
                                                collisionFramePosition=(-com).tolist(), physicsClientId=cid)
            else:
                shape = pb.createCollisionShape(pb.GEOM_MESH, vertices=(hull.vertices - com).tolist(),
                                                physicsClientId=cid)
            if layout == "packed":
                footprint = float(np.max(np.linalg.norm(hull.vertices[:, :2], axis=1)))
                xy = _packed_spot(footprint, placed, clutter_radius, rng)
                placed.append((xy, footprint))
                yaw = 2 * math.pi * rng.random()
                quat = np.array([0, 0, math.sin(yaw / 2), math.cos(yaw / 2)])
                height = 0.002
            elif layout in ("clutter", "pile"):
                r = clutter_radius * math.sqrt(rng.random())
                a = 2 * math.pi * rng.random()
                xy = np.array([r * math.cos(a), r * math.sin(a)])
                # A clutter mixes standing and toppled objects; a pile is all toppled.
                if layout == "clutter" and upright[k] and rng.random() < 0.6:
                    yaw = 2 * math.pi * rng.random()
                    quat = np.array([0, 0, math.sin(yaw / 2), math.cos(yaw / 2)])
                else:
                    quat = _random_quat(rng)
                # Start above every object already dropped whose footprint it overlaps: an object
                # spawned inside another's thin convex pieces stays stuck in them.
                v = (hull.vertices - com) @ _quat_to_matrix(quat).T
                lo, hi = xy + v[:, :2].min(0), xy + v[:, :2].max(0)
                height = max([0.005] + [top + 0.005 for (olo, ohi, top) in spawned
                                        if np.all(lo < ohi) and np.all(olo < hi)])
                spawned.append((lo, hi, height + float(np.ptp(v[:, 2]))))
            else:
                if n == 1:
                    xy = np.zeros(2)
                else:
                    a = 2 * math.pi * k / n
                    ring = spacing / (2 * math.sin(math.pi / n)) if n > 1 else 0.0
                    xy = ring * np.array([math.cos(a), math.sin(a)])
                yaw = 2 * math.pi * rng.random()
                if upright[k]:
                    quat = np.array([0, 0, math.sin(yaw / 2), math.cos(yaw / 2)])
                    height = 0.002
                else:
                    quat = _random_quat(rng)
                    height = 0.01 + float(np.max(hull.extents))
            rot = _quat_to_matrix(quat)
            # Place the body frame so the object's lowest point starts `height` above the table.
            low = float(np.min(((hull.vertices - com) @ rot.T)[:, 2]))
            pos = np.array([xy[0], xy[1], height - low])
            body = pb.createMultiBody(mass, shape, basePosition=pos.tolist(), baseOrientation=quat.tolist(),
                                      physicsClientId=cid)
            pb.changeDynamics(body, -1, lateralFriction=frictions[k], rollingFriction=ROLLING_FRICTION,
                              spinningFriction=SPINNING_FRICTION,
                              linearDamping=0.1, angularDamping=0.1, physicsClientId=cid)
            bodies.append(body)
            coms.append(com)
        steps = int(settle_seconds / TIME_STEP)
        for step in range(steps):
            pb.stepSimulation(physicsClientId=cid)
            if step > 120 and step % 60 == 0:
                speeds = [np.linalg.norm(pb.getBaseVelocity(b, physicsClientId=cid)[0]) for b in bodies]
                if max(speeds) < 1e-3:
                    break
        penetration = _deepest_penetration(pb, cid, bodies)
        poses = []
        for body, com in zip(bodies, coms):
            pos, quat = pb.getBasePositionAndOrientation(body, physicsClientId=cid)
            pose = np.eye(4)
            pose[:3, :3] = _quat_to_matrix(quat)
            pose[:3, 3] = np.asarray(pos) - pose[:3, :3] @ com  # body frame sits at the COM
            # Close pybullet's collision margin (about 1 mm) so the object touches the table.
            lowest = float(np.min(meshes[len(poses)].vertices @ pose[:3, :3].T[:, 2] + pose[2, 3]))
            if 0.0 < lowest < 0.005:
                pose[2, 3] -= lowest
            poses.append(pose)
        return poses, penetration
    finally:
        pb.disconnect(physicsClientId=cid)
