"""Grasp planning on one depth image: inpaint, sample antipodal candidates, find the jaws'
contacts, score every candidate by robust force closure, check collisions of all of them in one
Warp launch, and add robust Ferrari-Canny and gravity resistance for the best few; ranked output.

World frame: z up, table top at z = 0. The gripper approaches along the camera's optical axis,
as Dex-Net's image grasps do.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from scipy import ndimage

from pipeline.cameras import Camera
from pipeline.grasp import quality as Q
from pipeline.grasp.cem import CemConfig, cross_entropy
from pipeline.grasp.collision import CollisionResult, GripperGeometry, check_grasps, depth_to_points
from pipeline.grasp.inpaint import inpaint_depth
from pipeline.grasp.sampler import (Contacts, ImageGrasps, SamplerConfig, depth_gradient,
                                    image_directions_to_world, jaw_contacts, sample_antipodal)
from pipeline.engine.params import NonNegativeFloat, NonNegativeInt, PositiveFloat, Range


@dataclass
class QualityConfig:
    friction: PositiveFloat = 1.0
    """Friction coefficient of the contacts (Dex-Net 4.0: 1.0)."""
    samples: Annotated[int, Range(1, 10_000)] = 25
    """Perturbed copies of each grasp in the robust metrics."""
    sigma_translation: NonNegativeFloat = 0.005
    """Standard deviation of the grasp's position in the robust metrics, metres."""
    sigma_rotation: NonNegativeFloat = 0.01
    """Standard deviation of the grasp's rotation, radians."""
    sigma_friction: NonNegativeFloat = 0.1
    """Standard deviation of the friction coefficient."""
    top_k: NonNegativeInt = 10
    """Candidates (the best by robust force closure, collision-free first) that also get robust
    Ferrari-Canny (over the same perturbations, about 30 ms each) and gravity resistance."""
    mass: PositiveFloat = 0.2
    """Mass assumed for the object in the gravity-resistance metric, kg (the planner does not
    know it)."""
    force_limit: PositiveFloat = 20.0
    """Grip force per finger, N (YuMi: 20 N)."""
    torque_scaling: PositiveFloat = 1000.0
    """Torque scaling of Ferrari-Canny's wrench space (Dex-Net's robust Ferrari-Canny)."""


@dataclass
class CollisionConfig:
    approach_distance: NonNegativeFloat = 0.10
    """The gripper is swept from this far back along the approach to the grasp pose, metres."""
    table_offset: NonNegativeFloat = 0.005
    """No part of the gripper may come closer to the table plane than this, metres."""
    margin: NonNegativeFloat = 0.003
    """Every box of the gripper is grown by this much for the point test, metres: room for the
    robot's execution error (the execute stage's default is 1 mm per axis; with no margin and
    2 mm, 2 of the 10 best grasps on a singulated tape dispenser brought the palm down on it)."""
    opening_margins: list[Annotated[float, Range(0, 0.1)]] = field(default_factory=lambda: [0.02, 0.015, 0.01])
    """Narrower openings of the jaws for the approach, as metres each side of the grasp's contact
    width, tried widest first where the fully open gripper collides; the widest that is
    collision-free is the grasp's opening, which the execute stage opens to. Fully open, the YuMi's
    50 mm put a finger that goes inside a 41 mm beaker a few millimetres from the far wall, so
    that only exactly radial pinches of its rim were collision-free ([]: always fully open, as
    Dex-Net checks)."""
    point_stride: Annotated[int, Range(1, 64)] = 2
    """Every n-th pixel of the depth image (each way) goes into the collision point cloud."""
    geometry: GripperGeometry = field(default_factory=GripperGeometry)
    """The gripper's palm and fingers as boxes (the ABB YuMi smart gripper's)."""


@dataclass
class PlannedGrasps:
    """n candidates in rank order. World: centre (n, 3), closing (n, 3), approach (n, 3),
    width (n,) (contact distance), opening (n,) (the jaws' opening on the approach), contacts p1,
    p2 (n, 3); image: the sampled ImageGrasps; scores:
    robust force closure (n,), Ferrari-Canny and gravity resistance (n,) (NaN outside the top k),
    collision flags; com (n, 3), the object's estimated centre of mass (NaN outside the top k)."""

    image: ImageGrasps
    points: np.ndarray
    """(m, 3) the point cloud the grasps were collision-checked against."""
    centre: np.ndarray
    closing: np.ndarray
    approach: np.ndarray
    width: np.ndarray
    opening: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    com: np.ndarray
    found: np.ndarray
    robust_force_closure: np.ndarray
    ferrari_canny: np.ndarray
    gravity_resistance: np.ndarray
    colliding: np.ndarray
    table_hit: np.ndarray
    point_hits: np.ndarray

    def __len__(self) -> int:
        return len(self.width)

    def to_json(self) -> list[dict]:
        out = []
        for k in range(len(self)):
            fc, gr = self.ferrari_canny[k], self.gravity_resistance[k]
            out.append({
                "rank": k, "quality": float(self.robust_force_closure[k]), "collision_free": not bool(self.colliding[k]),
                "centre": self.centre[k].tolist(), "closing_axis": self.closing[k].tolist(),
                "approach": self.approach[k].tolist(), "width": float(self.width[k]),
                "opening": float(self.opening[k]),
                "contacts": [self.p1[k].tolist(), self.p2[k].tolist()], "centre_of_mass": None if np.isnan(self.com[k]).any() else self.com[k].tolist(),
                "metrics": {"robust_force_closure": float(self.robust_force_closure[k]),
                            "robust_ferrari_canny": None if np.isnan(fc) else float(fc),
                            "gravity_resistance": None if np.isnan(gr) else float(gr),
                            "contacts_found": bool(self.found[k]), "table_hit": bool(self.table_hit[k]),
                            "points_in_gripper": int(self.point_hits[k])},
                "image": {"u": float(self.image.centre[k, 0]), "v": float(self.image.centre[k, 1]),
                          "angle": float(self.image.angle[k]), "depth": float(self.image.depth[k])},
            })
        return out


def object_centres_of_mass(depth: np.ndarray, camera: Camera, contacts_mid: np.ndarray,
                           table_clearance: float = 0.005, depth_step: float = 0.005) -> np.ndarray:
    """(n, 3) centre-of-mass estimates for the objects between n grasps' jaws: the segment that
    holds the point nearest each grasp's contact midpoint, taken as solid columns down to the
    table (so the centre sits at half the mean height). Segments: pixels above the table,
    connected without a depth step of more than `depth_step` between neighbours, so objects that
    touch in the image but lie at different heights come apart."""
    h, w = depth.shape
    pts = depth_to_points(depth, camera.fx, camera.fy, camera.cx, camera.cy, camera.c2w).reshape(h, w, 3)
    gy, gx = np.gradient(depth.astype(np.float64))
    above = (pts[..., 2] > table_clearance) & (np.hypot(gx, gy) < depth_step)
    labels, count = ndimage.label(above)
    if count == 0:
        return contacts_mid.copy()
    idx = np.arange(1, count + 1)
    means = np.stack([ndimage.mean(pts[..., k], labels, idx) for k in range(3)], 1)
    means[:, 2] *= 0.5
    # The segment of the point nearest each midpoint (in 3D: looking down a bottle's neck, the
    # nearest pixel in the image plane may be its inside bottom).
    rows, cols = np.nonzero(above)
    flat = pts[rows, cols]
    nearest = np.argmin(((contacts_mid[:, None, :] - flat[None, ::7, :]) ** 2).sum(-1), 1) * 7
    return means[labels[rows[nearest], cols[nearest]] - 1]


def plan_grasps(depth: np.ndarray, camera: Camera, n: int, rng: np.random.Generator,
                sampler: SamplerConfig | None = None, quality: QualityConfig | None = None,
                collision: CollisionConfig | None = None, mask: np.ndarray | None = None,
                device: str = "cpu", timings: dict[str, float] | None = None,
                cem: CemConfig | None = None, obstacles: np.ndarray | None = None) -> PlannedGrasps:
    """Plan grasps on an (h, w) z-depth image (metres, NaN holes) seen by `camera`: n sampled
    candidates ranked, or with `cem`, every grasp the cross-entropy method scored. `obstacles`, if given,
    is a depth image of the same camera whose pixels that `depth` lacks (NaN there) the gripper
    must clear but never grasps: the speckles taken out of `depth`, which may be floaters or a
    small real part (a pawn's head). `timings`, if given, receives the seconds each part took."""
    clock = _Clock(timings)
    sampler = sampler or SamplerConfig()
    quality = quality or QualityConfig()
    collision = collision or CollisionConfig()
    filled = inpaint_depth(depth)
    points = depth_to_points(filled, camera.fx, camera.fy, camera.cx, camera.cy, camera.c2w,
                             stride=collision.point_stride)
    only = None
    if obstacles is not None:
        if obstacles.shape != depth.shape:
            raise ValueError(f"obstacles {obstacles.shape} and depth {depth.shape} differ in shape")
        only = np.where(np.isnan(depth), obstacles, np.nan)
        points = np.concatenate([points, depth_to_points(only, camera.fx, camera.fy, camera.cx, camera.cy,
                                                         camera.c2w, stride=collision.point_stride)])
    clock("inpaint")
    evaluate = _Evaluator(filled, camera, points, sampler, quality, collision, rng, device, clock)
    # The table is the world's z = 0 plane, as check_grasps takes it: the fingertips stop its
    # clearance over it.
    image = sample_antipodal(filled, camera, sampler, cem.seed_samples if cem else n, rng, mask, only,
                             floor=collision.table_offset)
    clock("sample")
    if cem is not None:
        image, _ = cross_entropy(image, lambda g: evaluate(g).score, camera, sampler.gripper_width, cem, rng, mask)
        clock("cross_entropy")
    e = evaluate(image)
    c, rfc, coll = e.contacts, e.rfc, e.collision
    centre, closing, approach, width, opening = e.centre, e.closing, e.approach, e.width, e.opening
    m = len(image)
    # Rank: collision-free first, then robust force closure.
    order = np.lexsort((-rfc, coll.colliding))
    # The centre of mass only matters to the metrics of the top k.
    k = min(quality.top_k, m)
    com = np.full((m, 3), np.nan)
    if k:
        com[:k] = object_centres_of_mass(filled, camera, centre[order[:k]])
    fc = np.full(m, np.nan)
    gr = np.full(m, np.nan)
    model = Q.ContactModel(friction=quality.friction)
    for rank in range(k):
        j = order[rank]
        if not c.found[j]:
            continue
        contacts = np.stack([c.p1[j], c.p2[j]])
        normals = np.stack([c.n1[j], c.n2[j]])
        fc[rank] = Q.robust_quality(Q.ferrari_canny, contacts, normals, com[rank], closing[j], model, rng,
                                    samples=quality.samples, sigma_trans=quality.sigma_translation,
                                    sigma_rot=quality.sigma_rotation, sigma_friction=quality.sigma_friction,
                                    torque_scaling=quality.torque_scaling)
        gr[rank] = Q.gravity_resistance(contacts, normals, com[rank], closing[j], model, quality.mass,
                                        quality.force_limit)[0]
    if k:
        head = rank_head(coll.colliding[order[:k]], gr[:k], rfc[order[:k]], fc[:k])
        order[:k], com[:k], fc[:k], gr[:k] = order[:k][head], com[:k][head], fc[:k][head], gr[:k][head]
    clock("top_k_metrics")
    sel = (lambda a: a[order])
    return PlannedGrasps(image.take(order), points,
                         sel(centre), sel(closing), sel(approach), sel(width), sel(opening), sel(c.p1), sel(c.p2), com,
                         sel(c.found), sel(rfc), fc, gr, sel(coll.colliding), sel(coll.table_hit),
                         sel(coll.point_hits))


def jaw_openings(width: np.ndarray, found: np.ndarray, gripper_width: float, margins) -> list[np.ndarray]:
    """The openings to try for each grasp, widest first: fully open, then its contact width plus
    each margin on both sides (at most fully open; fully open where no contacts were found)."""
    full = np.full(len(width), gripper_width)
    tries = [full]
    for margin in sorted(margins, reverse=True):
        tries.append(np.where(found, np.minimum(np.asarray(width) + 2.0 * margin, gripper_width), full))
    return tries


def rank_head(colliding: np.ndarray, gravity: np.ndarray, rfc: np.ndarray, fc: np.ndarray) -> np.ndarray:
    """The order of the top k candidates: collision-free ahead of colliding, then those that hold
    the object against gravity (Dex-NeRF's grasp quality in simulation: wrench resistance to
    gravity) ahead of those that do not, then robust force closure, which saturates at 1 for many
    grasps, with ties broken by robust Ferrari-Canny. NaN scores (no contacts) count as the worst."""
    resists = np.nan_to_num(gravity, nan=0.0) > 0
    return np.lexsort((-np.nan_to_num(fc, nan=-1.0), -np.nan_to_num(rfc, nan=-1.0), ~resists, colliding))


class _Clock:
    def __init__(self, timings: dict[str, float] | None):
        self.timings = timings
        self.last = time.perf_counter()

    def __call__(self, part: str) -> None:
        now = time.perf_counter()
        if self.timings is not None:
            self.timings[part] = self.timings.get(part, 0.0) + now - self.last
        self.last = now


@dataclass
class _Scored:
    contacts: Contacts
    centre: np.ndarray
    closing: np.ndarray
    approach: np.ndarray
    width: np.ndarray
    opening: np.ndarray
    rfc: np.ndarray
    collision: CollisionResult

    @property
    def score(self) -> np.ndarray:
        """What the cross-entropy method maximises: robust force closure of collision-free grasps
        with contacts, and a little for normals that face each other squarely (it breaks the ties
        of grasps at 1)."""
        c = self.contacts
        facing = -np.sum(c.n1 * c.n2, axis=1) if len(self.rfc) else np.zeros(0)
        return np.where(c.found & ~self.collision.colliding, self.rfc + 1e-3 * facing, -1.0)


class _Evaluator:
    """Contacts, robust force closure and the collision check of a set of image grasps."""

    def __init__(self, depth, camera, points, sampler, quality, collision, rng, device, clock):
        self.depth, self.camera, self.points = depth, camera, points
        self.sampler, self.quality, self.collision = sampler, quality, collision
        self.rng, self.device, self.clock = rng, device, clock
        # The contact normals' gradient, once for every set of grasps the cross-entropy method scores.
        self.gradient = depth_gradient(depth, sampler.depth_grad_sigma)

    def __call__(self, image: ImageGrasps) -> _Scored:
        camera, q, m = self.camera, self.quality, len(image)
        c = jaw_contacts(self.depth, camera, image, self.sampler.gripper_width, gradient=self.gradient)
        self.clock("contacts")
        approach = np.broadcast_to(camera.forward / np.linalg.norm(camera.forward), (m, 3)).copy()
        centre = 0.5 * (c.p1 + c.p2) if m else np.zeros((0, 3))
        closing = c.p2 - c.p1
        width = np.linalg.norm(closing, axis=1)
        closing = np.where(width[:, None] > 1e-9, closing / np.maximum(width, 1e-12)[:, None],
                           image_directions_to_world(camera, image.axis()))
        rfc = np.zeros(m)
        if m:
            rfc = Q.robust_force_closure(c.p1, c.p2, c.n1, c.n2, q.friction, self.rng, samples=q.samples,
                                         sigma_rot=q.sigma_rotation, sigma_friction=q.sigma_friction)
            rfc = np.where(c.found, rfc, 0.0)
        self.clock("robust_force_closure")
        coll, opening = None, None
        for tried in jaw_openings(width, c.found, self.sampler.gripper_width, self.collision.opening_margins):
            # Only the grasps still colliding are checked at the next, narrower opening.
            todo = np.arange(m) if coll is None else np.flatnonzero(coll.colliding & (tried < opening))
            if coll is not None and not len(todo):
                break
            r = check_grasps(centre[todo], closing[todo], approach[todo], tried[todo], self.points,
                             self.collision.geometry, approach_distance=self.collision.approach_distance,
                             table_offset=self.collision.table_offset, margin=self.collision.margin, max_hits=1,
                             device=self.device)
            if coll is None:
                coll, opening = r, tried.copy()
                continue
            ok = todo[~r.colliding]
            opening[ok] = tried[ok]
            coll.colliding[ok] = False
            coll.point_hits[ok] = 0
            coll.table_hit[ok] = False
        self.clock("collision")
        return _Scored(c, centre, closing, approach, width, opening, rfc, coll)
