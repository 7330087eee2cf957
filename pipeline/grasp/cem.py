"""The cross-entropy method over image grasps (gqcnn's CrossEntropyRobustGraspingPolicy, with
Dex-Net 4.0's settings as defaults): sample seeds, keep the best share, fit a Gaussian mixture to
their features, draw new grasps from it, repeat.

Features of an image grasp, as Dex-Net's Grasp2D.feature_vec: the jaw endpoints at +-width/2
along the closing axis (the gripper's full opening projected at the grasp's depth) and the depth,
[u1, v1, u2, v2, depth], standardised by the elite set's mean and deviation before fitting.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated

import numpy as np

from pipeline.cameras import Camera
from pipeline.grasp.sampler import ImageGrasps
from pipeline.engine.params import PositiveFloat, Range

GraspCount = Annotated[int, Range(1, 100_000)]
"""A number of grasps."""


@dataclass
class CemConfig:
    seed_samples: GraspCount = 512
    """Grasps sampled by the antipodal sampler to start from. Dex-Net 4.0 starts from 128, but
    its GQ-CNN scores a colliding grasp low rather than out: with our analytic score, 128 seeds on
    an upright wineglass held no collision-free grasp to refit to (its rim grasps are about 1 in
    200 samples); 512 find them (10 of 10 lifted), for about 0.2 s more."""
    gmm_samples: GraspCount = 64
    """Grasps drawn from the mixture in each iteration."""
    iterations: Annotated[int, Range(0, 100)] = 3
    """Refits of the mixture."""
    refit_fraction: Annotated[float, Range(0, 1, lo_open=True)] = 0.25
    """Share of the grasps, the best by score, that the mixture is fitted to."""
    component_fraction: Annotated[float, Range(0, 1, lo_open=True)] = 0.4
    """Mixture components per elite grasp (at least one)."""
    reg_covar: PositiveFloat = 0.01
    """Added to the diagonal of each component's covariance (standardised units)."""
    max_resamples: Annotated[int, Range(1, 10_000)] = 100
    """Draws per iteration at most, to get gmm_samples grasps whose centre lies in the image
    (and in the mask, when there is one)."""


def features(grasps: ImageGrasps, camera: Camera, gripper_width: float) -> np.ndarray:
    """(n, 5) [u1, v1, u2, v2, depth]."""
    half = gripper_width / 2 * camera.fx / grasps.depth
    axis = grasps.axis()
    p1 = grasps.centre - half[:, None] * axis
    p2 = grasps.centre + half[:, None] * axis
    return np.concatenate([p1, p2, grasps.depth[:, None]], 1)


def from_features(x: np.ndarray) -> ImageGrasps:
    """Image grasps from (n, 5) features: centre halfway, angle of the endpoint line."""
    p1, p2, depth = x[:, 0:2], x[:, 2:4], x[:, 4]
    d = p2 - p1
    angle = np.where(d[:, 0] == 0, math.pi / 2, np.arctan2(d[:, 1], d[:, 0]))
    centre = 0.5 * (p1 + p2)
    return ImageGrasps(centre, angle, depth, p1.copy(), p2.copy())


def fit_gmm(x: np.ndarray, components: int, reg_covar: float, rng: np.random.Generator,
            iterations: int = 100, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Gaussian mixture (weights (k,), means (k, d), full covariances (k, d, d)) fitted by EM to
    x (n, d), starting from uniform weights and means at k distinct data points."""
    n, d = x.shape
    k = max(1, min(components, n))
    means = x[rng.choice(n, k, replace=False)].copy()
    spread = np.cov(x.T).reshape(d, d) if n > 1 else np.zeros((d, d))  # one point has no covariance
    covs = np.repeat((spread + reg_covar * np.eye(d))[None], k, 0)
    weights = np.full(k, 1.0 / k)
    previous = -np.inf
    for _ in range(iterations):
        log_p = _log_gaussians(x, means, covs) + np.log(weights)[None]  # (n, k)
        top = log_p.max(1, keepdims=True)
        log_total = top[:, 0] + np.log(np.exp(log_p - top).sum(1))
        resp = np.exp(log_p - log_total[:, None])
        mass = resp.sum(0) + 1e-12
        weights = mass / n
        means = resp.T @ x / mass[:, None]
        for j in range(k):
            c = x - means[j]
            covs[j] = (resp[:, j, None] * c).T @ c / mass[j] + reg_covar * np.eye(d)
        likelihood = float(log_total.mean())
        if likelihood - previous < tol:
            break
        previous = likelihood
    return weights, means, covs


def _log_gaussians(x: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    d = x.shape[1]
    out = np.empty((len(x), len(means)))
    for j, (m, c) in enumerate(zip(means, covs)):
        chol = np.linalg.cholesky(c)
        z = np.linalg.solve(chol, (x - m).T)
        out[:, j] = -0.5 * (z * z).sum(0) - np.log(np.diag(chol)).sum() - 0.5 * d * math.log(2 * math.pi)
    return out


def sample_gmm(weights: np.ndarray, means: np.ndarray, covs: np.ndarray, count: int,
               rng: np.random.Generator) -> np.ndarray:
    which = rng.choice(len(weights), count, p=weights / weights.sum())
    chol = np.linalg.cholesky(covs)
    z = rng.standard_normal((count, means.shape[1]))
    return means[which] + np.einsum("nij,nj->ni", chol[which], z)


def cross_entropy(seeds: ImageGrasps, score: Callable[[ImageGrasps], np.ndarray], camera: Camera,
                  gripper_width: float, cfg: CemConfig, rng: np.random.Generator,
                  mask: np.ndarray | None = None) -> tuple[ImageGrasps, np.ndarray]:
    """Refine seed grasps by the cross-entropy method; returns every grasp it scored, the seeds
    first and then each iteration's draws, with their scores (the caller ranks them). `score`
    maps image grasps to (n,) values, higher better.

    Each refit is to the best of the latest set only, as Dex-Net's is; what comes back is all of
    them, because a refit can drift off a spot that only a few grasps fit, and its set then holds
    none of them (on a small glass pawn's true depth the last set held 0 or 64 collision-free
    grasps, by the draw of the generator)."""
    grasps, values = seeds, score(seeds)
    scored, scores = [grasps], [values]
    for _ in range(cfg.iterations):
        if len(grasps) == 0:
            break
        # Elites are the best of the grasps that score at all: a grasp that collides or finds no
        # contact scores -1, and a refit to such grasps drifts away from the few good ones (on an
        # upright flask 59 of 1000 samples are collision-free, and the refits lost all of them).
        order = np.argsort(-values)
        usable = order[values[order] > -1.0]
        elite = (usable if len(usable) else order)[:max(1, math.ceil(cfg.refit_fraction * len(grasps)))]
        x = features(grasps.take(elite), camera, gripper_width)
        mean, std = x.mean(0), x.std(0)
        std = np.where(std > 0, std, 1e-6)
        weights, means, covs = fit_gmm((x - mean) / std, math.ceil(cfg.component_fraction * len(elite)),
                                       cfg.reg_covar, rng)
        kept: list[np.ndarray] = []
        for _draw in range(cfg.max_resamples):
            y = sample_gmm(weights, means, covs, cfg.gmm_samples, rng) * std + mean
            ok = _inside(y, camera, mask)
            kept.extend(y[ok])
            if len(kept) >= cfg.gmm_samples:
                break
        if not kept:
            break
        grasps = from_features(np.asarray(kept[:cfg.gmm_samples]))
        values = score(grasps)
        scored.append(grasps)
        scores.append(values)
    return ImageGrasps.joined(scored), np.concatenate(scores)


def _inside(x: np.ndarray, camera: Camera, mask: np.ndarray | None) -> np.ndarray:
    centre = 0.5 * (x[:, 0:2] + x[:, 2:4])
    ok = ((centre[:, 0] >= 0) & (centre[:, 0] < camera.width) & (centre[:, 1] >= 0)
          & (centre[:, 1] < camera.height) & (x[:, 4] > 0))
    if mask is not None:
        u = np.clip(centre[:, 0].astype(int), 0, camera.width - 1)
        v = np.clip(centre[:, 1].astype(int), 0, camera.height - 1)
        ok &= mask[v, u]
    return ok

