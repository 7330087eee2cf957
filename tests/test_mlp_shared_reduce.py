"""The shared-memory networks' reduction of per-block weight-gradient partials into the five
gradients (kernels/nerf/mlp_shared.py; the reduction runs on any backend, the networks' kernels
only on CUDA, where benchmarks/mlp_shared_check.py checks them)."""

import numpy as np
import pytest

ti = pytest.importorskip("taichi")


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu():
    ti.init(arch=ti.cpu, default_fp=ti.f32, default_ip=ti.i32, offline_cache=True, log_level=ti.WARN)
    yield


@pytest.mark.parametrize("n", [1, 128 * 33 + 5])
def test_block_partials_add_into_each_gradient(n):
    from kernels.nerf import mlp_shared as S

    width, hidden = 16, 32
    shapes = [(hidden, width), (S.GEO, hidden), (hidden, S.COLOR_IN), (hidden, hidden), (3, hidden)]
    count = S.weight_count(width, hidden)
    assert count == sum(a * b for a, b in shapes)
    rng = np.random.default_rng(1)
    blocks = S.blocks(n)
    values = rng.normal(size=(blocks + 3, count)).astype(np.float32)  # rows past blocks(n) are not read
    partials = ti.ndarray(ti.f32, shape=values.shape)
    partials.from_numpy(values)
    parts = ti.ndarray(ti.f32, shape=(S.PARTS, count))
    before = [rng.normal(size=s).astype(np.float32) for s in shapes]
    grads = []
    for b in before:
        g = ti.ndarray(ti.f32, shape=b.shape)
        g.from_numpy(b)
        grads.append(g)
    S.reduce_partials(partials, parts, n, *grads)
    sums = values[:blocks].astype(np.float64).sum(0)
    at = 0
    for g, b, shape in zip(grads, before, shapes):
        size = shape[0] * shape[1]
        want = b + sums[at:at + size].reshape(shape)
        np.testing.assert_allclose(g.to_numpy(), want, rtol=1e-5, atol=1e-4)
        at += size
