"""Grasp-quality metrics against answers known by construction."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.grasp.quality import (
    ContactModel,
    ferrari_canny,
    force_closure,
    friction_cone_edges,
    gravity_resistance,
    perturb_jaw,
    project_bounded_simplex,
    robust_force_closure,
    robust_quality,
    rotate,
)

# Finger 1 at -x closes along +x onto a sphere (or box) centred at the origin.
CONTACTS = np.array([[-0.02, 0.0, 0.0], [0.02, 0.0, 0.0]])
NORMALS = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
CLOSING = np.array([1.0, 0.0, 0.0])
ORIGIN = np.zeros(3)


def tilted_normals(angle: float) -> np.ndarray:
    """Inward normals at `angle` from the contact line, both tilted towards +y."""
    return np.array([[np.cos(angle), np.sin(angle), 0.0], [-np.cos(angle), np.sin(angle), 0.0]])


def test_friction_cone_edges():
    normal = np.array([0.3, -0.4, np.sqrt(0.75)])
    edges = friction_cone_edges(normal, friction=0.7, faces=8)
    assert edges.shape == (8, 3)
    np.testing.assert_allclose(edges @ normal, 1.0)  # unnormalised: unit normal part
    tangential = edges - normal
    np.testing.assert_allclose(np.linalg.norm(tangential, axis=1), 0.7)
    # evenly spaced: 45 degrees between neighbours, and they cancel out
    cos_next = np.sum(tangential * np.roll(tangential, -1, 0), 1) / 0.49
    np.testing.assert_allclose(cos_next, np.cos(np.pi / 4))
    np.testing.assert_allclose(edges.sum(0), 8 * normal, atol=1e-12)


def test_rotate_matches_scipy():
    rng = np.random.default_rng(3)
    vectors, rotvecs = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    np.testing.assert_allclose(rotate(vectors, rotvecs), Rotation.from_rotvec(rotvecs).apply(vectors), atol=1e-12)
    np.testing.assert_allclose(rotate(vectors, np.zeros(3)), vectors)


def test_projection_known_points():
    np.testing.assert_allclose(project_bounded_simplex(np.array([0.5, -1.0, 0.2]), 2.0), [0.5, 0.0, 0.2])
    np.testing.assert_allclose(project_bounded_simplex(np.array([3.0, 1.0, -1.0]), 2.0), [2.0, 0.0, 0.0])
    np.testing.assert_allclose(project_bounded_simplex(np.array([2.0, 2.0]), 2.0), [1.0, 1.0])
    np.testing.assert_allclose(project_bounded_simplex(np.array([-1.0, -2.0]), 2.0), [0.0, 0.0])


def test_projection_is_optimal_against_every_vertex():
    """x is the projection of v onto a polytope iff (v - x) . (y - x) <= 0 for every vertex y;
    here the vertices are 0 and limit * e_i. Rows are projected independently."""
    rng = np.random.default_rng(0)
    limit = 1.5
    values = rng.normal(0.0, 2.0, (200, 5))
    projected = project_bounded_simplex(values, limit)
    assert np.all(projected >= 0) and np.all(projected.sum(1) <= limit + 1e-12)
    vertices = np.vstack([np.zeros(5), limit * np.eye(5)])
    for v, x in zip(values, projected):
        assert np.all((vertices - x) @ (v - x) <= 1e-10)
        np.testing.assert_allclose(project_bounded_simplex(v, limit), x)


def test_ferrari_canny_centred_grasp_is_positive():
    assert ferrari_canny(CONTACTS, NORMALS, ORIGIN, CLOSING) > 0.01


@pytest.mark.parametrize("com, shift", [([0.0, 0.01, 0.0], [0.0, 0.0, 0.0]), ([0.0, 0.0, 0.02], [0.0, 0.0, 0.0]),
                                        ([0.0, 0.0, 0.0], [0.0, 0.015, 0.0])])
def test_ferrari_canny_off_centre_is_lower(com, shift):
    centred = ferrari_canny(CONTACTS, NORMALS, ORIGIN, CLOSING)
    off = ferrari_canny(CONTACTS + np.array(shift), NORMALS, np.array(com), CLOSING)
    assert 0 < off < centred


def test_ferrari_canny_outside_friction_cone_is_zero():
    # 60 degrees from the contact line, beyond atan(0.5) = 26.6: every wrench has +y force
    normals = tilted_normals(np.radians(60))
    assert ferrari_canny(CONTACTS, normals, ORIGIN, CLOSING, ContactModel(friction=0.5)) == 0.0


def test_ferrari_canny_two_point_contacts_do_not_span_6d():
    # without torsion nothing resists a twist about the contact line
    assert ferrari_canny(CONTACTS, NORMALS, ORIGIN, CLOSING, ContactModel(soft=False)) == 0.0


def test_ferrari_canny_jaw_opening_away_is_zero():
    # closing the wrong way presses nothing (alpha = 0)
    assert ferrari_canny(CONTACTS, NORMALS, ORIGIN, -CLOSING) == 0.0


def test_force_closure_antipodal_and_tilted():
    mu = 0.5
    edge = np.arctan(mu)
    p1, p2 = CONTACTS[:1], CONTACTS[1:]
    for angle, expected in ((0.0, True), (edge - 1e-6, True), (edge + 1e-6, False), (np.radians(60), False)):
        n = tilted_normals(angle)
        assert force_closure(p1, p2, n[:1], n[1:], mu).tolist() == [expected]
    # an outward normal fails even on the contact line
    assert not force_closure(p1, p2, -NORMALS[:1], NORMALS[1:], mu)[0]


def test_force_closure_vectorised_matches_loop():
    rng = np.random.default_rng(1)
    count = 500
    p1, p2 = rng.normal(size=(count, 3)), rng.normal(size=(count, 3))
    line = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1, keepdims=True)
    n1 = line + rng.normal(0, 0.6, (count, 3))
    n2 = -line + rng.normal(0, 0.6, (count, 3))
    friction = rng.uniform(0.2, 1.2, count)
    vectorised = force_closure(p1, p2, n1, n2, friction)
    looped = []
    for i in range(count):
        u = line[i]
        angle1 = np.arccos(np.clip(n1[i] @ u / np.linalg.norm(n1[i]), -1, 1))
        angle2 = np.arccos(np.clip(-n2[i] @ u / np.linalg.norm(n2[i]), -1, 1))
        looped.append(max(angle1, angle2) <= np.arctan(friction[i]))
    assert vectorised.shape == (count,)
    assert 50 < vectorised.sum() < count - 50  # the sample has both outcomes
    np.testing.assert_array_equal(vectorised, looped)


def test_gravity_resistance_symmetric_hold():
    mass, mu, limit = 0.1, 1.0, 20.0
    quality, residual = gravity_resistance(CONTACTS, NORMALS, ORIGIN, CLOSING, ContactModel(friction=mu), mass, limit)
    assert residual < 1e-6
    # Vertical force comes from cone edges only: m g = mu sum_j lambda_j cos(theta_j) <= 2 mu ||lambda||
    # (Cauchy-Schwarz over the positive cosines of both 8-edge cones), so ||lambda|| >= m g / (2 mu).
    best = 2 * mu / (mass * 9.81) - 1 / (2 * limit)
    assert 0.95 * best < quality <= best + 1e-9


def test_gravity_resistance_fails_without_force_or_friction():
    weak = gravity_resistance(CONTACTS, NORMALS, ORIGIN, CLOSING, ContactModel(), 0.1, force_limit=0.1)
    slippery = gravity_resistance(CONTACTS, NORMALS, ORIGIN, CLOSING, ContactModel(friction=0.01, soft=False), 0.1)
    for quality, residual in (weak, slippery):
        assert quality == 0.0 and residual >= 1e-3
    # 0.1 N per finger at mu = 1 lifts at most 0.2 N of the 0.981 N weight
    assert weak[1] == pytest.approx((0.981 - 0.2) ** 2, rel=1e-3)


def test_gravity_resistance_heavier_is_lower():
    qualities = [gravity_resistance(CONTACTS, NORMALS, ORIGIN, CLOSING, ContactModel(), mass)[0]
                 for mass in (0.05, 0.1, 0.5, 2.0)]
    assert qualities[-1] > 0
    assert all(np.diff(qualities) < 0)


def test_robust_force_closure_perfect_vs_marginal():
    mu = 0.5
    perfect = robust_force_closure(CONTACTS[:1], CONTACTS[1:], NORMALS[:1], NORMALS[1:], mu,
                                   np.random.default_rng(0), samples=200)
    edge = tilted_normals(np.arctan(mu))
    marginal = robust_force_closure(CONTACTS[:1], CONTACTS[1:], edge[:1], edge[1:], mu,
                                    np.random.default_rng(0), samples=200)
    assert perfect[0] >= 0.9
    assert marginal[0] < 0.7


def test_robust_force_closure_deterministic_and_fast():
    rng = np.random.default_rng(2)
    count = 1000
    p1 = rng.normal(0, 0.01, (count, 3))
    p2 = p1 + rng.normal(0, 0.03, (count, 3))
    line = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1, keepdims=True)
    n1, n2 = line + rng.normal(0, 0.3, (count, 3)), -line + rng.normal(0, 0.3, (count, 3))
    first = robust_force_closure(p1, p2, n1, n2, 0.5, np.random.default_rng(7))
    again = robust_force_closure(p1, p2, n1, n2, 0.5, np.random.default_rng(7))
    assert first.shape == (count,) and np.all((first >= 0) & (first <= 1))
    np.testing.assert_array_equal(first, again)
    timings = []
    for _ in range(3):
        start = time.perf_counter()
        robust_force_closure(p1, p2, n1, n2, 0.5, rng, samples=25)
        timings.append(time.perf_counter() - start)
    assert min(timings) < 0.1


def test_perturb_jaw_slides_contacts_on_tangent_planes():
    same, closing = perturb_jaw(CONTACTS, NORMALS, CLOSING, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(same, CONTACTS)
    # on flat faces x = +-0.02, a jaw moved by (3, 1, 0) mm touches them 1 mm higher up in y
    moved, closing = perturb_jaw(CONTACTS, NORMALS, CLOSING, np.array([0.003, 0.001, 0.0]), np.zeros(3))
    np.testing.assert_allclose(moved, [[-0.02, 0.001, 0.0], [0.02, 0.001, 0.0]], atol=1e-15)
    np.testing.assert_allclose(closing, CLOSING)


def test_robust_quality():
    model = ContactModel()
    nominal = ferrari_canny(CONTACTS, NORMALS, ORIGIN, CLOSING, model)
    noiseless = robust_quality(ferrari_canny, CONTACTS, NORMALS, ORIGIN, CLOSING, model, np.random.default_rng(0),
                               samples=3, sigma_trans=0.0, sigma_rot=0.0, sigma_friction=0.0)
    assert noiseless == pytest.approx(nominal)
    noisy = [robust_quality(ferrari_canny, CONTACTS, NORMALS, ORIGIN, CLOSING, model, np.random.default_rng(5))
             for _ in range(2)]
    assert noisy[0] == noisy[1]
    assert 0 < noisy[0] < nominal  # noise moves the contact line off the centre of mass
    held = robust_quality(gravity_resistance, CONTACTS, NORMALS, ORIGIN, CLOSING, model, np.random.default_rng(0),
                          samples=5, mass=0.1)
    assert held > 0


def test_grasps_that_hold_against_gravity_rank_ahead_of_better_closures_that_do_not():
    from pipeline.grasp.planner import rank_head

    colliding = np.array([True, False, False, False, False])
    gravity = np.array([1.0, 0.0, 0.5, 0.3, np.nan])  # nan: no contacts, no score
    rfc = np.array([1.0, 1.0, 0.8, 0.8, np.nan])
    fc = np.array([0.1, 0.01, 0.001, 0.002, np.nan])
    # D and C hold (equal closure: Ferrari-Canny decides), B does not though its closure is best,
    # E has no contacts, A collides whatever its scores.
    assert rank_head(colliding, gravity, rfc, fc).tolist() == [3, 2, 1, 4, 0]
