"""How grasps are planned on a depth image, as one configuration: small floating patches set
aside as obstacles, then Dex-Net 4.0's cross-entropy method or plain ranking of sampled grasps.
The grasp stage plans once on an input's depth; the declutter stage plans at every step."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np

from pipeline.engine.params import NonNegativeInt, Range
from pipeline.grasp.cem import CemConfig
from pipeline.grasp.planner import CollisionConfig, PlannedGrasps, QualityConfig, plan_grasps
from pipeline.grasp.sampler import SamplerConfig


@dataclass
class PlanConfig:
    speckle_px: NonNegativeInt = 150
    """Patches of depth of at most this many pixels that stand more than 1 cm apart from all
    around them (a NeRF's floaters, or a small real part such as a pawn's head) are never
    grasped, but the gripper must still clear them (0: treat them as any other depth)."""
    policy: Literal["cem", "rank"] = "cem"
    """cem: Dex-Net 4.0's cross-entropy method (`[cem]`), which refines sampled seeds and ranks
    its last set; rank: sample `candidates` grasps and rank them all."""
    candidates: Annotated[int, Range(1, 100_000)] = 1000
    """Grasps sampled and ranked by the rank policy."""
    cem: CemConfig = field(default_factory=CemConfig)
    """The cross-entropy method's seeds, mixture refits and iterations."""
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    """The antipodal sampler on the depth image (Dex-Net 4.0's settings)."""
    quality: QualityConfig = field(default_factory=QualityConfig)
    """The grasp-quality metrics and their perturbations."""
    collision: CollisionConfig = field(default_factory=CollisionConfig)
    """The approach sweep of the gripper against the point cloud and the table."""
    attempts: Annotated[int, Range(1, 100)] = 5
    """Plannings of the depth at most: when one ends with no collision-free grasp that has some
    robust force closure, the planner samples afresh and plans again, up to this many times in
    all, and keeps the first that has one (else the last). The cross-entropy method can settle
    on a family of grasps that are collision-free but never in force closure when none of its
    seeds scored: on a NeRF's ragged vessel rims a round's last step went from 193 such grasps
    to 91 good ones on the third planning."""


def plan(depth: np.ndarray, camera, cfg: PlanConfig, rng: np.random.Generator, mask: np.ndarray | None = None,
         device: str = "cpu") -> tuple[PlannedGrasps, np.ndarray, int]:
    """The grasps planned on an (h, w) z-depth (metres, NaN holes) of `camera`, ranked (planned
    again from fresh samples, up to `cfg.attempts` times, while none is collision-free with some
    force closure); the depth they were planned on (speckles taken out) and how many speckle
    pixels were taken out. ValueError when nothing but speckles is left."""
    from pipeline.grasp.speckles import remove_speckles

    cleaned, speckles = remove_speckles(depth, cfg.speckle_px)
    if not np.isfinite(cleaned).any():
        raise ValueError(f"the depth holds nothing but speckles of at most {cfg.speckle_px} pixels")
    for _ in range(cfg.attempts):
        planned = plan_grasps(cleaned, camera, cfg.candidates, rng, cfg.sampler, cfg.quality, cfg.collision, mask,
                              device, cem=cfg.cem if cfg.policy == "cem" else None,
                              obstacles=depth if speckles else None)
        if np.any(~planned.colliding & (planned.robust_force_closure > 0)):
            break
    return planned, cleaned, speckles
