"""kernels/launch.py's short launch path: the same results as Taichi's own path for every kind of
argument our kernels take (ndarrays of several dtypes and ranks, signed and unsigned integers,
floats, vec3, template values, return values), taken only where it applies, and dropped when
Taichi is started again."""

import numpy as np
import pytest

ti = pytest.importorskip("taichi")

from kernels import launch  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu():
    ti.init(arch=ti.cpu, offline_cache=True, log_level=ti.WARN)
    yield


def body(x: ti.types.ndarray(), y: ti.types.ndarray(), codes: ti.types.ndarray(), n: ti.i32, seed: ti.u32,
         scale: ti.f32, shift: ti.math.vec3, power: ti.template()) -> ti.f32:
    """y[i, c] = scale * x[i]^power + shift[c] + codes[i] + (seed mod 7); returns sum of y."""
    total = 0.0
    for i, c in ti.ndrange(n, 3):
        v = scale * x[i] ** power + shift[c] + ti.cast(codes[i], ti.f32) + ti.cast(seed % 7, ti.f32)
        y[i, c] = v
        total += v
    return total


def nd(values, dtype):
    a = ti.ndarray(dtype, shape=values.shape)
    a.from_numpy(values)
    return a


def run(kernel, power, n=5, seed=2 ** 31 + 3):
    x = nd(np.linspace(0.5, 2.0, 8).astype(np.float32), ti.f32)
    codes = nd(np.arange(8, dtype=np.uint8), ti.u8)
    y = nd(np.zeros((8, 3), np.float32), ti.f32)
    total = kernel(x, y, codes, n, seed, 1.5, ti.math.vec3(0.25, -1.0, 2.0), power)
    return total, y.to_numpy()


def test_short_path_matches_taichis_own():
    ordinary, fast = ti.kernel(body), launch.kernel(body)
    for power in (1, 2, 3, 2):  # a new instance per template value, then one seen before
        for n in (5, 8):
            want_total, want_y = run(ordinary, power, n)
            got_total, got_y = run(fast, power, n)
            np.testing.assert_array_equal(got_y, want_y)
            assert got_total == pytest.approx(want_total, rel=1e-6)
            assert np.count_nonzero(want_y) == 3 * n
    if launch.ENABLED:
        # The first call of each of the three instances compiles through Taichi's path.
        assert fast.short_launches == 8 - 3


def test_arguments_it_does_not_take_go_through_taichi():
    fast = launch.kernel(body)
    x = np.linspace(0.5, 2.0, 8).astype(np.float32)  # a numpy array: Taichi's path
    y = np.zeros((8, 3), np.float32)
    codes = np.arange(8, dtype=np.uint8)
    for _ in range(3):
        fast(x, y, codes, 8, 3, 1.0, ti.math.vec3(0, 0, 0), 1)
    assert fast.short_launches == 0
    np.testing.assert_allclose(y[:, 0], x + codes + 3, rtol=1e-6)
    with pytest.raises(Exception):  # a wrong argument is still Taichi's error
        fast(x, y, codes, 8, 3, 1.0)


def test_a_float_for_an_integer_is_taichis_error_after_the_first_call_too():
    fast = launch.kernel(body)
    run(fast, 1)
    with pytest.raises(Exception):
        run(fast, 1, n=4.5)


def test_a_new_taichi_runtime_drops_the_compiled_instances():
    fast = launch.kernel(body)
    first = run(fast, 2)
    run(fast, 2)
    ti.init(arch=ti.cpu, offline_cache=True, log_level=ti.WARN)
    again = run(fast, 2)  # would launch the old runtime's kernel without the check
    np.testing.assert_array_equal(again[1], first[1])
    assert again[0] == pytest.approx(first[0])
