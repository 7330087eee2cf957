"""Analytic quality of a two-finger parallel-jaw grasp, in Dex-Net's conventions (dex-net's
quality.py and contacts.py; our own code).

A grasp is:
  - `contacts` (2, 3): world points in metres; contacts[0] is finger 1's;
  - `normals` (2, 3): unit surface normals pointing INTO the object at those points;
  - `closing` (3,): the unit jaw axis from finger 1 towards finger 2. Finger 1 pushes along
    +closing, finger 2 along -closing;
  - `com` (3,): the object's centre of mass, about which torques are taken.
A wrench is the 6-vector [force; torque_scaling * torque].

Ferrari-Canny and gravity resistance cost a convex hull or a small QP each, so a planner ranks many
candidates with the vectorised `robust_force_closure` and scores only the best few with
`robust_quality`.

Perturbations (robust metrics): the jaw moves rigidly about the grasp centre (translation, then a
small rotation); the object does not, so the normals stay the object's and each contact slides on
its local tangent plane to where the perturbed finger meets it. (Moving the normals with the jaw
would leave every angle between normal and contact line unchanged, so pose noise would do nothing.)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import ConvexHull, QhullError

GRAVITY = np.array([0.0, 0.0, -9.81])
"""World gravity, m/s^2."""
RESISTED_RESIDUAL = 1e-3
"""Gravity is resisted when ||G lambda - w||^2 (N^2, torques in N m) is below this."""
MIN_FRICTION = 0.05
"""Sampled friction coefficients are clipped from below at this."""


@dataclass(frozen=True)
class ContactModel:
    friction: float = 1.0
    """Coulomb friction coefficient mu."""
    cone_faces: int = 8
    """Edges K of the polyhedral friction cone."""
    soft: bool = True
    """Soft fingers add torsional friction about the normal; two point contacts need it to span 6D."""
    finger_radius: float = 0.005
    """Radius r of the soft contact patch, metres: torsion limit pi r^2 mu times the normal force."""


def tangent_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) unit normals -> (t1, t2), each (..., 3), with (t1, t2, n) right-handed orthonormal."""
    # Cross with the world axis least aligned with n, so the cross product is never small.
    helper = np.zeros_like(normals)
    np.put_along_axis(helper, np.argmin(np.abs(normals), -1)[..., None], 1.0, -1)
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    return t1, np.cross(normals, t1)


def friction_cone_edges(normal: np.ndarray, friction: float, faces: int = 8) -> np.ndarray:
    """(3,) inward unit normal -> (faces, 3) edges n + mu (cos(2 pi j/K) t1 + sin(2 pi j/K) t2),
    not normalised (as in Dex-Net: the normal component of every edge is 1)."""
    t1, t2 = tangent_basis(normal)
    angles = 2 * np.pi * np.arange(faces) / faces
    return normal + friction * (np.cos(angles)[:, None] * t1 + np.sin(angles)[:, None] * t2)


def grasp_matrix(contacts: np.ndarray, normals: np.ndarray, com: np.ndarray, closing: np.ndarray,
                 model: ContactModel, torque_scaling: float) -> list[np.ndarray]:
    """Per-finger wrench bases: a list of two (6, k) blocks, k = K (+ 2 if soft). Columns are
    alpha_i [f_ij; s (p_i - c) x f_ij] and, if soft, +-alpha_i [0; s pi r^2 mu n_i], where
    alpha_i = max(d_i . n_i, 0) is the normal force the closing jaw (d_i = +-closing) can press."""
    closing = np.asarray(closing, float)
    blocks = []
    for finger, push in enumerate((closing, -closing)):
        normal = normals[finger] / np.linalg.norm(normals[finger])
        alpha = max(float(push @ normal), 0.0)  # a jaw moving away from the surface presses nothing
        forces = friction_cone_edges(normal, model.friction, model.cone_faces)
        torques = np.cross(contacts[finger] - com, forces)
        columns = [np.hstack([forces, torque_scaling * torques])]
        if model.soft:
            torsion = torque_scaling * np.pi * model.finger_radius ** 2 * model.friction * normal
            columns.append(np.hstack([np.zeros((2, 3)), np.stack([torsion, -torsion])]))
        blocks.append(alpha * np.vstack(columns).T)
    return blocks


def ferrari_canny(contacts: np.ndarray, normals: np.ndarray, com: np.ndarray, closing: np.ndarray,
                  model: ContactModel = ContactModel(), torque_scaling: float = 1000.0) -> float:
    """Ferrari-Canny L1 epsilon quality: the distance from the origin to the nearest facet of the
    convex hull of the grasp-matrix columns, 0 unless the origin is strictly inside. Default
    torque scaling 1000 as in Dex-Net's robust_ferrari_canny config."""
    wrenches = np.hstack(grasp_matrix(contacts, normals, com, closing, model, torque_scaling))  # (6, M)
    scale = max(np.abs(wrenches).max(), 1e-12)
    # A hull that is flat in some direction cannot contain the origin strictly; qhull with "QJ"
    # would joggle it into a sliver instead of failing, so test the rank first.
    if np.linalg.matrix_rank(wrenches, tol=1e-9 * scale) < 6:
        return 0.0
    try:
        hull = ConvexHull(wrenches.T, qhull_options="QJ")
    except (QhullError, ValueError):
        return 0.0
    # equations rows are [unit normal, offset], normal . x + offset <= 0 inside: the origin's
    # distance to a facet plane is -offset, and it is inside only if every offset is negative.
    distance = float(-hull.equations[:, -1].max())
    return distance if distance > 1e-10 * scale else 0.0


def project_bounded_simplex(values: np.ndarray, limit: float) -> np.ndarray:
    """Euclidean projection of each row of `values` (..., k) onto {x >= 0, sum x <= limit}."""
    clipped = np.maximum(values, 0.0)
    over = clipped.sum(-1) > limit
    if not over.any():
        return clipped
    # Where clipping is not enough the projection lies on sum x = limit: the simplex projection
    # (sort-based, Duchi et al. 2008) x = max(v - theta, 0).
    rows = values[over]
    ordered = -np.sort(-rows, -1)
    cumulative = np.cumsum(ordered, -1) - limit
    ranks = np.arange(1, rows.shape[-1] + 1)
    count = np.sum(ordered - cumulative / ranks > 0, -1, keepdims=True)
    theta = np.take_along_axis(cumulative, count - 1, -1) / count
    out = clipped.copy()
    out[over] = np.maximum(rows - theta, 0.0)
    return out


def _bounded_least_squares(basis: np.ndarray, target: np.ndarray, fingers: int, limit: float,
                           iterations: int = 500) -> np.ndarray:
    """min 0.5 ||basis x - target||^2 over x >= 0 with each finger's block (basis columns split in
    `fingers` equal parts) summing to <= limit. FISTA with adaptive restart, from x = 0 (which
    favours small-norm solutions where several fit equally well). basis (6, M) -> x (M,)."""
    gram, rhs = basis.T @ basis, basis.T @ target
    lipschitz = float(np.linalg.eigvalsh(gram)[-1])
    x = np.zeros(basis.shape[1])
    if lipschitz <= 1e-15:
        return x
    momentum_point, t = x, 1.0
    for _ in range(iterations):
        step = momentum_point - (gram @ momentum_point - rhs) / lipschitz
        x_new = project_bounded_simplex(step.reshape(fingers, -1), limit).ravel()
        if (momentum_point - x_new) @ (x_new - x) > 0:  # momentum points uphill: restart it
            t = 1.0
        t_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        momentum_point = x_new + (t - 1.0) / t_new * (x_new - x)
        converged = np.abs(x_new - x).max() < 1e-12
        x, t = x_new, t_new
        if converged:
            break
    return x


def gravity_resistance(contacts: np.ndarray, normals: np.ndarray, com: np.ndarray, closing: np.ndarray,
                       model: ContactModel = ContactModel(), mass: float = 0.1,
                       force_limit: float = 20.0) -> tuple[float, float]:
    """Can the fingers hold the object against gravity? Solves min ||G lambda - w||^2 over
    lambda >= 0 with each finger's entries summing to <= force_limit (N; YuMi: 20), where
    w = [-mass g; 0] and G uses torque scaling 1 (torques in N m about the COM). Returns
    (quality, residual): quality = 1/||lambda|| - 1/(2 force_limit) if residual < 1e-3, else 0."""
    blocks = grasp_matrix(contacts, normals, com, closing, model, torque_scaling=1.0)
    basis = np.hstack(blocks)
    target = np.concatenate([-mass * GRAVITY, np.zeros(3)])
    forces = _bounded_least_squares(basis, target, len(blocks), force_limit)
    residual = float(np.sum((basis @ forces - target) ** 2))
    if residual >= RESISTED_RESIDUAL:
        return 0.0, residual
    return 1.0 / (np.linalg.norm(forces) + 1e-9) - 1.0 / (2.0 * force_limit), residual


def rotate(vectors: np.ndarray, rotation_vectors: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by exp(skew(xi)) for rotation vectors xi (..., 3) (Rodrigues)."""
    angle = np.linalg.norm(rotation_vectors, axis=-1, keepdims=True)
    axis = rotation_vectors / np.maximum(angle, 1e-300)
    cos, sin = np.cos(angle), np.sin(angle)
    along = np.sum(axis * vectors, -1, keepdims=True)
    return vectors * cos + np.cross(axis, vectors) * sin + axis * along * (1.0 - cos)


def _within_cone(cosine: np.ndarray, friction: np.ndarray) -> np.ndarray:
    """angle <= atan(mu), written as cos(angle) >= cos(atan(mu)) = 1 / sqrt(1 + mu^2)."""
    return cosine >= 1.0 / np.sqrt(1.0 + np.square(friction)) - 1e-12


def force_closure(p1: np.ndarray, p2: np.ndarray, n1: np.ndarray, n2: np.ndarray,
                  friction: float | np.ndarray) -> np.ndarray:
    """Nguyen's two-contact force-closure test: the line between the contacts lies inside both
    friction cones. p1, p2, n1, n2 (N, 3) (inward normals), friction scalar or (N,) -> bool (N,)."""
    p1, p2, n1, n2 = (np.atleast_2d(np.asarray(a, float)) for a in (p1, p2, n1, n2))
    line = p2 - p1
    length = np.linalg.norm(line, axis=-1)
    line = line / np.maximum(length, 1e-300)[:, None]
    n1 = n1 / np.linalg.norm(n1, axis=-1, keepdims=True)
    n2 = n2 / np.linalg.norm(n2, axis=-1, keepdims=True)
    friction = np.asarray(friction, float)
    return ((length > 0) & _within_cone(np.sum(n1 * line, -1), friction)
            & _within_cone(-np.sum(n2 * line, -1), friction))


def robust_force_closure(p1: np.ndarray, p2: np.ndarray, n1: np.ndarray, n2: np.ndarray,
                         friction: float | np.ndarray, rng: np.random.Generator, samples: int = 25,
                         sigma_rot: float = 0.01, sigma_friction: float = 0.1) -> np.ndarray:
    """Fraction of perturbed samples that pass `force_closure`, for N grasps at once: the jaw
    rotates by exp(skew(xi)), xi ~ N(0, sigma_rot^2 I) about the grasp centre, and friction is
    N(mu, sigma_friction^2) clipped at 0.05. The contacts slide on their tangent planes so they
    stay on the jaw line, whose direction is the rotated axis. A jaw translation does not change
    that direction, so it cannot change the test and is not sampled. Arrays (N, 3) -> (N,)."""
    p1, p2, n1, n2 = (np.atleast_2d(np.asarray(a, float)) for a in (p1, p2, n1, n2))
    count = len(p1)
    line = p2 - p1
    length = np.linalg.norm(line, axis=-1, keepdims=True)
    line = line / np.maximum(length, 1e-300)
    n1 = n1 / np.linalg.norm(n1, axis=-1, keepdims=True)
    n2 = n2 / np.linalg.norm(n2, axis=-1, keepdims=True)
    lines = rotate(line[:, None, :], rng.normal(0.0, sigma_rot, (count, samples, 3)))  # (N, S, 3)
    mean_friction = np.broadcast_to(np.asarray(friction, float), (count,))[:, None]
    frictions = np.maximum(mean_friction + rng.normal(0.0, sigma_friction, (count, samples)), MIN_FRICTION)
    passes = (_within_cone(np.einsum("nsi,ni->ns", lines, n1), frictions)
              & _within_cone(-np.einsum("nsi,ni->ns", lines, n2), frictions))
    return passes.mean(1) * (length[:, 0] > 0)


def perturb_jaw(contacts: np.ndarray, normals: np.ndarray, closing: np.ndarray, translation: np.ndarray,
                rotation_vector: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Move the jaw by a translation (3,) and a rotation vector (3,) about the grasp centre.
    Returns (contacts (2, 3), closing (3,)): each finger's travel line through its contact moves
    with the jaw, and the new contact is where it meets the contact's tangent plane (the object
    stays put, so the normals do not change)."""
    centre = contacts.mean(0)
    origins = rotate(contacts - centre, rotation_vector) + centre + translation
    new_closing = rotate(np.asarray(closing, float), rotation_vector)
    facing = normals @ new_closing  # (2,)
    travel = np.einsum("ij,ij->i", normals, contacts - origins) / np.where(np.abs(facing) > 1e-6, facing, np.inf)
    return origins + travel[:, None] * new_closing, new_closing


def robust_quality(metric: Callable[..., float | tuple], contacts: np.ndarray, normals: np.ndarray,
                   com: np.ndarray, closing: np.ndarray, model: ContactModel, rng: np.random.Generator,
                   samples: int = 25, sigma_trans: float = 0.005, sigma_rot: float = 0.01,
                   sigma_friction: float = 0.1, **metric_kwargs) -> float:
    """Mean of `metric(contacts, normals, com, closing, model, **metric_kwargs)` (a float, or a
    tuple whose first entry is the quality, as `gravity_resistance` returns) over `samples`
    perturbations: jaw translation ~ N(0, sigma_trans^2 I), rotation vector ~ N(0, sigma_rot^2 I),
    friction ~ N(mu, sigma_friction^2) clipped at 0.05 (see `perturb_jaw`)."""
    translations = rng.normal(0.0, sigma_trans, (samples, 3))
    rotation_vectors = rng.normal(0.0, sigma_rot, (samples, 3))
    frictions = np.maximum(rng.normal(model.friction, sigma_friction, samples), MIN_FRICTION)
    values = []
    for translation, rotation_vector, friction in zip(translations, rotation_vectors, frictions):
        moved, moved_closing = perturb_jaw(contacts, normals, closing, translation, rotation_vector)
        value = metric(moved, normals, com, moved_closing, replace(model, friction=float(friction)),
                       **metric_kwargs)
        values.append(value[0] if isinstance(value, tuple) else value)
    return float(np.mean(values))
