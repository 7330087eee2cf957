"""The Adam kernels against a numpy transcription of the update rule."""

import numpy as np
import pytest

ti = pytest.importorskip("taichi")


@pytest.fixture(scope="module", autouse=True)
def taichi_f64():
    ti.init(arch=ti.cpu, default_fp=ti.f64, default_ip=ti.i32, offline_cache=True, log_level=ti.WARN)
    yield


def adam_reference(p, g, m, v, lr, b1, b2, eps, step, l2, skip_zero):
    c1, c2 = (float(np.float32(1 - b ** step)) for b in (b1, b2))
    lr, b1, b2, eps, l2 = (float(np.float32(x)) for x in (lr, b1, b2, eps, l2))  # the kernel's scalars are float32
    touched = (g != 0) if skip_zero else np.ones(g.shape, bool)
    gg = g + l2 * p
    m_new = b1 * m + (1 - b1) * gg
    v_new = b2 * v + (1 - b2) * gg * gg
    p_new = p - lr * (m_new / c1) / (np.sqrt(v_new / c2) + eps)
    return np.where(touched, p_new, p), np.where(touched, m_new, m), np.where(touched, v_new, v)


@pytest.mark.parametrize("shape,skip_zero", [((4, 8, 2), True), ((4, 8, 3), False), ((5, 7), False), ((5, 7), True)])
def test_adam_matches_reference(shape, skip_zero):
    from kernels.nerf import adam

    rng = np.random.default_rng(0)
    p = rng.normal(size=shape)
    m, v = rng.normal(size=shape) * 0.1, rng.random(shape) * 0.1
    g = rng.normal(size=shape) * (rng.random(shape) < 0.5)
    if len(shape) == 3:
        g[1, 5:] = g[3, 3:] = 0.0  # the backward never writes entries a level does not use
    arrays = []
    for a in (p, g, m, v):
        nd = ti.ndarray(ti.f64, shape=shape)
        nd.from_numpy(a)
        arrays.append(nd)
    rows = None
    if len(shape) == 3:  # a hash table: levels 1 and 3 use fewer entries (dense coarse levels)
        rows = ti.ndarray(ti.i32, shape=(shape[0],))
        rows.from_numpy(np.array([8, 5, 8, 3], np.int32))
    adam.adam_step(*arrays, 0.01, 0.9, 0.99, 1e-15, 7, 1e-3, skip_zero, rows)
    expected = adam_reference(p, g, m, v, 0.01, 0.9, 0.99, 1e-15, 7, 1e-3, skip_zero)
    if rows is not None:
        unused = np.arange(shape[1])[None, :, None] >= rows.to_numpy()[:, None, None]
        expected = [np.where(unused, old, new) for old, new in zip((p, m, v), expected)]
    for got, want in zip((arrays[0], arrays[2], arrays[3]), expected):
        np.testing.assert_allclose(got.to_numpy(), want, rtol=1e-10, atol=1e-14)
    assert not arrays[1].to_numpy().any(), "the step leaves the gradient zeroed for the next backward"
    if skip_zero:
        untouched = g == 0
        np.testing.assert_array_equal(arrays[0].to_numpy()[untouched], p[untouched])


def test_adam_over_several_matrices_in_one_launch():
    """adam_matrices: seven matrices of different shapes (two launches, the second with unused
    slots) each stepped exactly as adam_step steps it alone."""
    from kernels.nerf import adam

    rng = np.random.default_rng(1)
    shapes = [(4, 6), (6, 4), (3, 5), (1, 9), (7, 7), (2, 3), (5, 1)]
    host, arrays = [], []
    for shape in shapes:
        values = (rng.normal(size=shape), rng.normal(size=shape), rng.normal(size=shape) * 0.1,
                  rng.random(shape) * 0.1)
        host.append(values)
        nds = []
        for a in values:
            nd = ti.ndarray(ti.f64, shape=shape)
            nd.from_numpy(a)
            nds.append(nd)
        arrays.append(nds)
    adam.adam_matrices(*([a[k] for a in arrays] for k in range(4)), 0.01, 0.9, 0.99, 1e-15, 3, 1e-3)
    for (p, g, m, v), nds in zip(host, arrays):
        expected = adam_reference(p, g, m, v, 0.01, 0.9, 0.99, 1e-15, 3, 1e-3, False)
        for got, want in zip((nds[0], nds[2], nds[3]), expected):
            np.testing.assert_allclose(got.to_numpy(), want, rtol=1e-10, atol=1e-14)
        assert not nds[1].to_numpy().any()
