"""The cross-entropy method's parts: grasp features, the Gaussian mixture, and the loop."""

import numpy as np

from pipeline.cameras import Camera
from pipeline.grasp.cem import CemConfig, cross_entropy, features, fit_gmm, from_features, sample_gmm
from pipeline.grasp.sampler import ImageGrasps


def camera():
    c2w = np.eye(4)
    c2w[2, 3] = 0.7
    return Camera(516, 386, 552.5, 552.5, 258, 193, c2w)


def grasps(n, rng):
    centre = rng.uniform([100, 100], [400, 300], (n, 2))
    return ImageGrasps(centre, rng.uniform(-np.pi / 2, np.pi / 2, n), rng.uniform(0.66, 0.7, n),
                       centre.copy(), centre.copy())


def test_features_round_trip():
    rng = np.random.default_rng(0)
    g = grasps(20, rng)
    back = from_features(features(g, camera(), 0.05))
    np.testing.assert_allclose(back.centre, g.centre, atol=1e-9)
    np.testing.assert_allclose(back.depth, g.depth)
    np.testing.assert_allclose(np.cos(2 * back.angle), np.cos(2 * g.angle), atol=1e-9)  # an axis: angle mod pi


def test_mixture_finds_two_clusters():
    rng = np.random.default_rng(1)
    a = rng.normal([0, 0, 0], 0.1, (200, 3))
    b = rng.normal([3, -2, 1], 0.1, (100, 3))
    weights, means, covs = fit_gmm(np.concatenate([a, b]), 2, 1e-6, rng)
    order = np.argsort(means[:, 0])
    np.testing.assert_allclose(means[order], [[0, 0, 0], [3, -2, 1]], atol=0.05)
    np.testing.assert_allclose(weights[order], [2 / 3, 1 / 3], atol=0.01)
    draws = sample_gmm(weights, means, covs, 3000, rng)
    assert abs((draws[:, 0] > 1.5).mean() - 1 / 3) < 0.03


def test_cross_entropy_moves_towards_what_scores_best():
    rng = np.random.default_rng(2)
    cam = camera()
    target = np.array([300.0, 150.0])

    def score(g):
        return -np.linalg.norm(g.centre - target, axis=1)

    seeds = grasps(128, rng)
    cfg = CemConfig()
    final, values = cross_entropy(seeds, score, cam, 0.05, cfg, rng)
    assert len(final) == 128 + cfg.iterations * cfg.gmm_samples
    last = values[-cfg.gmm_samples:]  # the last refit's draws
    assert np.median(-last) < 0.5 * np.median(-score(seeds))


def test_grasps_that_do_not_score_never_become_elites():
    # As on an upright flask: most seeds collide (score -1), a few near one spot score 0..1.
    rng = np.random.default_rng(3)
    cam = camera()
    good = np.array([250.0, 200.0])

    def score(g):
        d = np.linalg.norm(g.centre - good, axis=1)
        return np.where(d < 15, 1 - d / 15, -1.0)

    seeds = grasps(128, rng)
    assert 0 < (score(seeds) > -1).sum() <= 4
    cfg = CemConfig()
    final, values = cross_entropy(seeds, score, cam, 0.05, cfg, rng)
    assert (values[-cfg.gmm_samples:] > -1).mean() > 0.5  # the refits stay on the few grasps that work


def test_no_grasp_scored_on_the_way_is_lost():
    # A refit can drift off a narrow spot that only a few seeds hit (on a small glass pawn the
    # last set held 0 or 64 collision-free grasps by the draw of the generator): every grasp
    # scored, seeds included, comes back with its score.
    cam = camera()
    good = np.array([250.0, 200.0])

    def score(g):
        d = np.linalg.norm(g.centre - good, axis=1)
        return np.where(d < 3, 1 - d / 3, -1.0)

    for seed in range(4):
        rng = np.random.default_rng(seed)
        seeds = grasps(512, rng)
        cfg = CemConfig()
        final, values = cross_entropy(seeds, score, cam, 0.05, cfg, rng)
        assert len(final) == len(values) == 512 + cfg.iterations * cfg.gmm_samples
        np.testing.assert_array_equal(final.centre[:512], seeds.centre)
        np.testing.assert_allclose(values, score(final))
        assert values.max() >= score(seeds).max()
