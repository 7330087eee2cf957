"""Every handwritten NeRF backward against central finite differences, in float64 on small
random inputs: relative error under 1e-4."""

import numpy as np
import pytest

ti = pytest.importorskip("taichi")

TOL = 1e-4
H = 1e-6


@pytest.fixture(scope="module", autouse=True)
def taichi_f64():
    ti.init(arch=ti.cpu, default_fp=ti.f64, default_ip=ti.i32, offline_cache=True, log_level=ti.WARN)
    yield


def nd(values):
    values = np.asarray(values)
    a = ti.ndarray(ti.f64 if values.dtype.kind == "f" else ti.i32, shape=values.shape)
    a.from_numpy(values)
    return a


def zeros(shape):
    a = ti.ndarray(ti.f64, shape=shape)
    a.fill(0)
    return a


def finite_difference(loss, x: np.ndarray) -> np.ndarray:
    """d loss / d x by central differences; `loss` takes the array and returns a float."""
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        old = x[idx]
        x[idx] = old + H
        up = loss(x)
        x[idx] = old - H
        down = loss(x)
        x[idx] = old
        g[idx] = (up - down) / (2 * H)
    return g


def rel_error(a, b) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


@pytest.mark.parametrize("per_level", [False, True])  # atomic scatter (GPU) and level-owned (CPU)
def test_hash_encoding_backward(per_level):
    from kernels.nerf import hashgrid

    rng = np.random.default_rng(0)
    levels, size, feats, n = 3, 64, 2, 6
    # Cells per side along x, y, z (fewer along a short axis, FieldConfig.aspect): 3 * 3 * 2 = 18
    # vertices <= 64, dense; 5 * 4 * 5 = 100 and 8 * 6 * 4 = 192 > 64, hashed.
    res = np.array([[2, 2, 1], [4, 3, 4], [7, 5, 3]], np.int32)
    table = rng.normal(size=(levels, size, feats))
    points = rng.uniform(0.01, 0.99, size=(n, 3))
    weights = rng.normal(size=(n, levels * feats))
    pts, res_nd, out = nd(points), nd(res), zeros((n, levels * feats))

    def loss(t):
        hashgrid.encode_forward(pts, nd(t), res_nd, out, n)
        return float((out.to_numpy() * weights).sum())

    grad = zeros(table.shape)
    hashgrid.encode_backward(pts, nd(weights), res_nd, grad, n, per_level)
    analytic = grad.to_numpy()
    assert rel_error(analytic, finite_difference(loss, table.copy())) < TOL
    assert np.count_nonzero(analytic[1]) > 0 and np.count_nonzero(analytic[2]) > 0


def test_hash_encoding_input_backward():
    """The features' gradient with respect to the sample positions (for camera refinement), at
    dense and hashed levels."""
    from kernels.nerf import hashgrid

    rng = np.random.default_rng(3)
    levels, size, feats, n = 3, 64, 2, 7
    res = np.array([[2, 2, 1], [4, 3, 4], [7, 5, 3]], np.int32)
    table, res_nd = nd(rng.normal(size=(levels, size, feats))), nd(res)
    points = rng.uniform(0.01, 0.99, size=(n, 3))
    weights = rng.normal(size=(n, levels * feats))
    out = zeros((n, levels * feats))

    def loss(p):
        hashgrid.encode_forward(nd(p), table, res_nd, out, n)
        return float((out.to_numpy() * weights).sum())

    grad = zeros((n, 3))
    hashgrid.encode_input_backward(nd(points), table, res_nd, nd(weights), grad, n, feats)
    assert rel_error(grad.to_numpy(), finite_difference(loss, points.copy())) < TOL


@pytest.mark.parametrize("per_level", [False, True])
def test_hash_encoding_backward_with_the_points_gradient(per_level):
    """encode_backward asked for the points' gradient too (in one pass on the per-level path):
    the table's gradient as without it, the points' against finite differences."""
    from kernels.nerf import hashgrid

    rng = np.random.default_rng(4)
    levels, size, feats, n = 3, 64, 2, 7
    res = np.array([[2, 2, 1], [4, 3, 4], [7, 5, 3]], np.int32)
    table, res_nd = nd(rng.normal(size=(levels, size, feats))), nd(res)
    points = rng.uniform(0.01, 0.99, size=(n, 3))
    weights = nd(rng.normal(size=(n, levels * feats)))
    out = zeros((n, levels * feats))

    def loss(p):
        hashgrid.encode_forward(nd(p), table, res_nd, out, n)
        return float((out.to_numpy() * weights.to_numpy()).sum())

    alone, both, grad_points = zeros(table.shape), zeros(table.shape), zeros((n, 3))
    hashgrid.encode_backward(nd(points), weights, res_nd, alone, n, per_level)
    hashgrid.encode_backward(nd(points), weights, res_nd, both, n, per_level, table=table, grad_points=grad_points,
                             grad_points_levels=zeros((levels, n, 3)))
    np.testing.assert_array_equal(both.to_numpy(), alone.to_numpy())
    assert rel_error(grad_points.to_numpy(), finite_difference(loss, points.copy())) < TOL


def test_spherical_harmonics_direction_backward():
    """The view encoding's gradient with respect to the direction, from the colour input's
    gradient at its 16 coefficient columns (after 5 others)."""
    from kernels.nerf import activations, sh

    rng = np.random.default_rng(5)
    n, k = 6, 5
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    raw, weights = nd(rng.normal(size=(n, k))), rng.normal(size=(n, k + 16))
    sigma, color_in = zeros((n,)), zeros((n, k + 16))

    def loss(d):
        activations.density_and_color_input(raw, nd(d), sigma, color_in, n)
        return float((color_in.to_numpy()[:, k:] * weights[:, k:]).sum())

    grad = zeros((n, 3))
    sh.sh_input_backward(nd(dirs), nd(weights), k, grad, n)
    assert rel_error(grad.to_numpy(), finite_difference(loss, dirs.copy())) < TOL


@pytest.mark.parametrize("run", [1, 4, 16])
def test_hash_encoding_backward_in_runs_matches_level_owned(run):
    """The GPU's scatter (runs of consecutive samples summed while they stay in one cell) adds
    what the CPU's level-owned scatter adds: samples along three rays (so runs stay in a cell
    at the coarse levels and cross cells at the fine ones), runs crossing from one ray to the
    next, a last partial run, and samples of zero gradient among them."""
    from kernels.nerf import hashgrid

    rng = np.random.default_rng(5)
    levels, size, feats = 4, 512, 2
    res = np.array([[2, 2, 2], [5, 5, 3], [16, 16, 16], [40, 40, 20]], np.int32)  # 27 and 144 vertices dense; 4913 and 35 301 hashed
    starts, ends = rng.uniform(0.05, 0.3, size=(3, 3)), rng.uniform(0.7, 0.95, size=(3, 3))
    points = np.concatenate([a + (b - a) * np.linspace(0, 1, 25)[:, None] for a, b in zip(starts, ends)])
    n = len(points)  # 75: four runs of 16 and one of 11
    weights = rng.normal(size=(n, levels * feats))
    weights[rng.random(n) < 0.2] = 0.0
    pts, res_nd = nd(points), nd(res)
    grads = {}
    for per_level in (True, False):
        grads[per_level] = zeros((levels, size, feats))
        hashgrid.RUN, old = run, hashgrid.RUN
        try:
            hashgrid.encode_backward(pts, nd(weights), res_nd, grads[per_level], n, per_level)
        finally:
            hashgrid.RUN = old
    want = grads[True].to_numpy()
    assert np.count_nonzero(want[3]) > 8 * 30, "the finest level's samples fall in many cells"
    np.testing.assert_allclose(grads[False].to_numpy(), want, rtol=1e-12, atol=1e-12)


def test_hash_encoding_interpolates_the_table():
    from kernels.nerf import hashgrid

    table = np.zeros((1, 27, 1))
    for z in range(3):
        for y in range(3):
            for x in range(3):
                table[0, x + 3 * (y + 3 * z), 0] = 1.0 * x + 10.0 * y + 100.0 * z  # a linear function
    points = np.array([[0.25, 0.5, 0.75], [0.1, 0.9, 0.3]])
    out = zeros((2, 1))
    hashgrid.encode_forward(nd(points), nd(table), nd(np.array([[2, 2, 2]], np.int32)), out, 2)
    expected = 2 * points @ np.array([1.0, 10.0, 100.0])
    np.testing.assert_allclose(out.to_numpy()[:, 0], expected, rtol=1e-12)


def test_hash_encoding_with_fewer_cells_along_an_axis():
    """A level of 4 x 2 x 1 cells (a flat box's cubic cells): vertices indexed x + 5 (y + 3 z)."""
    from kernels.nerf import hashgrid

    table = np.zeros((1, 30, 1))
    for z in range(2):
        for y in range(3):
            for x in range(5):
                table[0, x + 5 * (y + 3 * z), 0] = 1.0 * x + 10.0 * y + 100.0 * z
    points = np.array([[0.25, 0.5, 0.75], [0.1, 0.9, 0.3], [0.99, 0.01, 0.5]])
    out = zeros((3, 1))
    hashgrid.encode_forward(nd(points), nd(table), nd(np.array([[4, 2, 1]], np.int32)), out, 3)
    np.testing.assert_allclose(out.to_numpy()[:, 0], points @ np.array([4.0, 20.0, 100.0]), rtol=1e-12)


def test_cubic_cells_follow_the_box():
    from pipeline.nerf.field import FieldConfig, box_aspect

    aspect = box_aspect([[-0.4, -0.4, -0.01], [0.4, 0.4, 0.07]])
    assert aspect == pytest.approx((1.0, 1.0, 0.1))
    res = FieldConfig(levels=3, base_resolution=16, max_resolution=64, aspect=aspect).resolutions()
    np.testing.assert_array_equal(res, [[16, 16, 2], [31, 31, 3], [63, 63, 6]])  # floor(16 * 2^l), as before
    np.testing.assert_array_equal(FieldConfig(levels=3, base_resolution=16, max_resolution=64).resolutions(),
                                  [[16, 16, 16], [31, 31, 31], [63, 63, 63]])


def test_a_level_too_fine_for_a_dense_table_is_hashed_even_past_int32_vertex_counts():
    # At 1479 cells a side, (res + 1)^3 = 3.2e9 vertices overflows a 32-bit count: the level must
    # still be hashed (Instant-NGP's default 16 levels up to 2048 have such a level).
    from kernels.nerf import hashgrid

    res, size = 1479, 16
    table = np.arange(size, dtype=np.float64).reshape(1, size, 1)
    corner = np.array([3, 5, 7])
    out = zeros((1, 1))
    hashgrid.encode_forward(nd(((corner + 1e-9) / res)[None]), nd(table), nd(np.array([[res, res, res]], np.int32)), out, 1)
    h = (3 ^ ((5 * 2654435761) & 0xFFFFFFFF) ^ ((7 * 805459861) & 0xFFFFFFFF)) & (size - 1)
    assert out.to_numpy()[0, 0] == pytest.approx(float(h), abs=1e-5)


# Layers with outputs in multiples of 4 run register-blocked (with a tail of n % 4 samples),
# others one output per task, unrolled up to 16 inputs, a plain loop beyond: test each.
# Weight gradients of inputs wider than 32 are summed in blocks of 32 (40: a partial block).
# The GPU's kernels run on the CPU too: the weight gradient's 4 x 4 tiles (`tiled`, with partial
# tiles at the edges of 18, 17, 5 and 3), the input-major weights (`major`), and 8-sample tiles
# of the layers (n = 7 is all tail, n = 19 two tiles and a tail).
@pytest.mark.parametrize("tiled,major,rows", [(False, False, 4), (True, True, 4), (True, True, 8)])
@pytest.mark.parametrize("k,m,j", [(5, 4, 3), (20, 18, 17), pytest.param(24, 20, 8, marks=pytest.mark.slow),
                                   pytest.param(40, 36, 4, marks=pytest.mark.slow)])
def test_two_layer_mlp_backward(k, m, j, tiled, major, rows, monkeypatch):
    """y = W2 relu(W1 x): the input gradient with the ReLU's backward fused in, and both weight
    gradients."""
    from kernels.nerf import mlp

    monkeypatch.setitem(mlp.TILE_ROWS, major, rows)

    rng = np.random.default_rng(1)
    n = 19 if rows == 8 else 7
    x, w1, w2, weights = rng.normal(size=(n, k)), rng.normal(size=(m, k)), rng.normal(size=(j, m)), rng.normal(size=(n, j))
    h, y = zeros((n, m)), zeros((n, j))

    def loss(xv, w1v, w2v):
        mlp.linear_forward(nd(xv), nd(w1v.T.copy() if major else w1v), h, n, 1, major)
        mlp.linear_forward(h, nd(w2v.T.copy() if major else w2v), y, n, 0, major)
        return float((y.to_numpy() * weights).sum())

    loss(x, w1, w2)
    gy = nd(weights.copy())
    gh, gx, gw1, gw2 = zeros((n, m)), zeros((n, k)), zeros((m, k)), zeros((j, m))
    mlp.linear_backward_weight(gy, h, gw2, zeros((j * 3 * m,)), n, 3, tiled)
    mlp.linear_backward_input(gy, nd(w2 if major else w2.T.copy()), gh, n, h, major)  # dy W2, zero where clamped
    assert 0 < (h.to_numpy() > 0).mean() < 1, "the ReLU clamps some units and passes others"
    mlp.linear_backward_weight(gh, nd(x), gw1, zeros((m * 3 * k,)), n, 3, tiled)
    mlp.linear_backward_input(gh, nd(w1 if major else w1.T.copy()), gx, n, None, major)
    assert rel_error(gx.to_numpy(), finite_difference(lambda v: loss(v, w1, w2), x.copy())) < TOL
    assert rel_error(gw1.to_numpy(), finite_difference(lambda v: loss(x, v, w2), w1.copy())) < TOL
    assert rel_error(gw2.to_numpy(), finite_difference(lambda v: loss(x, w1, v), w2.copy())) < TOL


@pytest.mark.parametrize("count,n,chunks", [(5, 37, 5), (7, 37, 5), (5, 139, 70), (5, 2047, 1024)])
def test_weight_gradients_of_several_layers_in_one_launch(count, n, chunks):
    """mlp.linear_backward_weights (the GPU's five layers a launch) adds each layer's
    grad_y^T x to its gradient, as linear_backward_weight does alone: layers with partial tiles
    (3, 17, 18 wide), more slices than samples in a slice, seven layers in two launches, the
    slices summed in parts of one (5 slices), of three with a partial last part (70) and of 32
    (the GPU's 1024), every slice holding samples."""
    from kernels.nerf import mlp

    rng = np.random.default_rng(4)
    shapes = [(3, 32), (17, 18), (16, 4), (8, 5), (32, 16), (1, 9), (4, 4)][:count]
    layers, want = [], []
    for outs, ins in shapes:
        gy, x, start = rng.normal(size=(n, outs)), rng.normal(size=(n, ins)), rng.normal(size=(outs, ins))
        layers.append((nd(gy), nd(x), nd(start)))
        want.append(start + gy.T @ x)
    mlp.linear_backward_weights(layers, zeros((sum(o * i for o, i in shapes) * chunks,)), n, chunks)
    for (_, _, got), expected in zip(layers, want):
        np.testing.assert_allclose(got.to_numpy(), expected, rtol=1e-12, atol=1e-12)


def test_activations_backward():
    """sigma = exp(raw[:, 0]) and the colour input [raw, SH(dir)] in one pass, and its backward
    (the colour input's gradient plus the density's); colour = sigmoid."""
    from kernels.nerf import activations as act

    rng = np.random.default_rng(2)
    n, k = 6, 3
    raw = rng.normal(size=(n, k))
    d = rng.normal(size=(n, 3))
    dirs = nd(d / np.linalg.norm(d, axis=1, keepdims=True))
    gs, gin, gc = rng.normal(size=n), rng.normal(size=(n, k + 16)), rng.normal(size=(n, 3))
    sigma, color_in, rgb = zeros((n,)), zeros((n, k + 16)), zeros((n, 3))

    def loss_density(r):
        act.density_and_color_input(nd(r), dirs, sigma, color_in, n)
        return float((sigma.to_numpy() * gs).sum() + (color_in.to_numpy() * gin).sum())

    def loss_color(r):
        act.color_forward(nd(r), rgb, n)
        return float((rgb.to_numpy() * gc).sum())

    loss_density(raw)
    assert np.allclose(color_in.to_numpy()[:, :k], raw)
    assert np.allclose(color_in.to_numpy()[:, k], 0.28209479177387814)  # the SH's constant term
    g = zeros((n, k))
    act.density_and_color_input_backward(nd(raw), nd(gs), nd(gin), g, n, 1e30)
    assert rel_error(g.to_numpy(), finite_difference(loss_density, raw.copy())) < TOL
    g3 = zeros((n, 3))
    act.color_forward(nd(raw), rgb, n)
    act.color_backward(rgb, nd(gc), g3, n)
    assert rel_error(g3.to_numpy(), finite_difference(loss_color, raw.copy())) < TOL


def composite_train(pieces: bool):
    """render.composite_train, or the GPU's composite_train_pieces with its scratch."""
    from kernels.nerf import render

    if not pieces:
        return render.composite_train

    def run(sigma, rgb, delta, starts, counts, bg, target, g_sigma, g_rgb, g_bg, ray_loss, r, t_stop):
        scratch = zeros((r, render.PIECES + 2, 4))
        render.composite_train_pieces(sigma, rgb, delta, starts, counts, bg, target, g_sigma, g_rgb, g_bg, ray_loss,
                                      scratch, r, t_stop)
    return run


@pytest.mark.parametrize("pieces", [False, True])
@pytest.mark.parametrize("t_stop", [0.0, 1e-3])
def test_volume_rendering_backward(t_stop, pieces):
    """The training's fused rendering (a thread a ray, or a thread a piece of a ray): its loss
    (the mean squared error of the pixels it renders, which must match composite_forward's
    pixels) and that loss's gradients."""
    from kernels.nerf import render

    rng = np.random.default_rng(3)
    counts = np.array([5, 0, 7, 3, 19], np.int32)  # fewer samples than pieces, and more
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    s, r = int(counts.sum()), len(counts)
    sigma = rng.uniform(0.5, 40.0, s) * (4.0 if t_stop else 1.0)  # dense enough to stop some rays early
    rgb = rng.uniform(0.1, 0.9, (s, 3))
    delta = rng.uniform(0.01, 0.1, s)
    t = np.cumsum(delta)
    bg = rng.uniform(size=(r, 3))
    target = rng.uniform(size=(r, 3))
    out_rgb, out_d, out_a, ray_loss = zeros((r, 3)), zeros((r,)), zeros((r,)), zeros((r,))
    g_sigma, g_rgb, g_bg = zeros((s,)), zeros((s, 3)), zeros((r, 3))
    fixed = dict(delta=nd(delta), t=nd(t), starts=nd(starts), counts=nd(counts), target=nd(target))

    def run(sig, col, b):
        composite_train(pieces)(nd(sig), nd(col), fixed["delta"], fixed["starts"], fixed["counts"], nd(b),
                                fixed["target"], g_sigma, g_rgb, g_bg, ray_loss, r, t_stop)
        return float(ray_loss.to_numpy().sum())

    loss = run(sigma, rgb, bg)
    render.composite_forward(nd(sigma), nd(rgb), fixed["delta"], fixed["t"], fixed["starts"], fixed["counts"],
                             nd(bg), out_rgb, out_d, out_a, r, t_stop)
    assert loss == pytest.approx(float(((out_rgb.to_numpy() - target) ** 2).mean()), rel=1e-12)
    gs, gc, gb = g_sigma.to_numpy(), g_rgb.to_numpy(), g_bg.to_numpy()
    assert rel_error(gs, finite_difference(lambda v: run(v, rgb, bg), sigma.copy())) < TOL
    assert rel_error(gc, finite_difference(lambda v: run(sigma, v, bg), rgb.copy())) < TOL
    assert rel_error(gb, finite_difference(lambda v: run(sigma, rgb, v), bg.copy())) < TOL
    if t_stop:
        assert (gs == 0).any()  # some samples lie past the stopping point


@pytest.mark.parametrize("t_stop", [0.0, 3e-3, 0.1])
def test_pieces_of_rays_render_as_whole_rays(t_stop):
    """The GPU's rendering in pieces gives the serial kernel's loss and gradients on many rays
    of every length, stopping in every piece."""
    rng = np.random.default_rng(11)
    counts = rng.integers(0, 60, 200).astype(np.int32)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    s, r = int(counts.sum()), len(counts)
    sigma = rng.uniform(0.0, 30.0, s) * rng.uniform(0.0, 3.0, s).round()  # empty stretches too
    arrays = [nd(sigma), nd(rng.uniform(size=(s, 3))), nd(rng.uniform(0.01, 0.1, s)), nd(starts), nd(counts),
              nd(rng.uniform(size=(r, 3))), nd(rng.uniform(size=(r, 3)))]
    results = []
    for pieces in (False, True):
        out = [nd(np.full(shape, np.nan)) for shape in [(s,), (s, 3), (r, 3), (r,)]]
        composite_train(pieces)(*arrays, *out, r, t_stop)
        results.append([o.to_numpy() for o in out])
    for serial, pieces in zip(*results):
        assert np.isfinite(pieces).all()
        assert np.allclose(pieces, serial, rtol=1e-9, atol=1e-12)
    if t_stop:
        assert (results[1][0] == 0).mean() > 0.05  # many samples past a ray's stopping point


def _packed_rays(seed: int, counts: list[int], t_stop: float):
    """Rays of `counts` samples packed as the kernels take them: (starts, counts, sigma, delta,
    and per ray its weights w_i with samples past the stopping point at 0 and its opacities
    alpha_i); denser where t_stop is set, so that some rays stop early."""
    rng = np.random.default_rng(seed)
    counts = np.array(counts, np.int32)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    s = int(counts.sum())
    sigma = rng.uniform(0.5, 40.0, s) * (4.0 if t_stop else 1.0)
    delta = rng.uniform(0.01, 0.1, s)
    per_ray = []
    for a, b in zip(starts, starts + counts):
        alpha = 1 - np.exp(-sigma[a:b] * delta[a:b])
        trans = np.cumprod(np.concatenate([[1.0], 1 - alpha]))[:-1]
        per_ray.append((slice(a, b), np.where(trans < t_stop, 0.0, trans * alpha), np.where(trans < t_stop, 0.0, alpha)))
    return starts, counts, sigma, delta, per_ray


def _check_sigma_gradient(loss, sigma: np.ndarray, t_stop: float) -> None:
    """loss(sigma, grad) adds its gradient into grad: against finite differences, and nothing
    added past a ray's stopping point."""
    g = nd(np.full(len(sigma), 0.25))  # added to what is there
    loss(sigma, g)
    assert rel_error(g.to_numpy() - 0.25, finite_difference(loss, sigma.copy())) < TOL
    if t_stop:
        assert (g.to_numpy() == 0.25).any()  # some samples lie past the stopping point


@pytest.mark.parametrize("t_stop", [0.0, 1e-3])
def test_distortion_loss_backward(t_stop):
    from kernels.nerf import render

    starts, counts, sigma, delta, per_ray = _packed_rays(5, [6, 0, 1, 9], t_stop)
    s, r = len(sigma), len(counts)
    t = np.cumsum(delta)
    fixed = [nd(delta), nd(t), nd(starts), nd(counts)]
    weight = 0.75  # exact in the kernel's float32 argument

    def loss(sig, grad=None):
        return render.distortion_backward(nd(sig), *fixed, grad if grad is not None else zeros((s,)), r, t_stop,
                                          weight)

    # The loss against its definition, summed over all pairs of samples.
    expected = 0.0
    for ray, w, _ in per_ray:
        tr = t[ray]
        expected += (w[:, None] * w[None, :] * np.abs(tr[:, None] - tr[None, :])).sum() + (w ** 2 * delta[ray]).sum() / 3
    assert loss(sigma) == pytest.approx(weight * expected / r, rel=1e-12)
    _check_sigma_gradient(loss, sigma, t_stop)


@pytest.mark.parametrize("t_stop", [0.0, 1e-3])
@pytest.mark.parametrize("cap", [0.12, 10.0])
def test_capped_distortion_backward(t_stop, cap):
    from kernels.nerf import capped_distortion

    starts, counts, sigma, delta, per_ray = _packed_rays(7, [8, 0, 1, 11], t_stop)
    s, r = len(sigma), len(counts)
    t = np.cumsum(delta)
    fixed = [nd(delta), nd(t), nd(starts), nd(counts)]
    weight = 0.625

    def loss(sig, grad=None):
        return capped_distortion.capped_distortion_backward(nd(sig), *fixed, grad if grad is not None else zeros((s,)),
                                                            zeros((s,)), zeros((s,)), r, t_stop, weight, cap)

    # The loss against its definition, every pair's distance capped; a cap longer than every
    # ray is the full distortion loss.
    expected = 0.0
    for ray, w, _ in per_ray:
        gap = np.minimum(np.abs(t[ray][:, None] - t[ray][None, :]), cap)
        expected += (w[:, None] * w[None, :] * gap).sum() + (w ** 2 * delta[ray]).sum() / 3
    assert loss(sigma) == pytest.approx(weight * expected / r, rel=1e-5)
    if cap > t[-1]:
        from kernels.nerf import render

        full = render.distortion_backward(nd(sigma), *fixed, zeros((s,)), r, t_stop, weight)
        assert loss(sigma) == pytest.approx(full, rel=1e-5)
    else:
        assert any((np.abs(t[ray][:, None] - t[ray][None, :]) >= cap).any() for ray, _, _ in per_ray)
    _check_sigma_gradient(loss, sigma, t_stop)


@pytest.mark.parametrize("t_stop", [0.0, 1e-3])
@pytest.mark.parametrize("cap", [0.12, 10.0])
def test_capped_distortion_backward_pieces(t_stop, cap):
    """The GPU's capped distortion (a ray's work over many threads, after composite_train_pieces)
    against the one-thread-a-ray kernel, and its gradient against finite differences; a ray of
    150 samples has several samples in each of its FINE pieces."""
    from kernels.nerf import capped_distortion, capped_distortion_pieces, render

    starts, counts, sigma, delta, per_ray = _packed_rays(7, [8, 0, 1, 11, 150], t_stop)
    s, r = len(sigma), len(counts)
    t = np.cumsum(delta)
    rng = np.random.default_rng(4)
    fixed = [nd(delta), nd(t), nd(starts), nd(counts)]
    colour = [nd(rng.uniform(0, 1, (s, 3))), nd(delta), nd(starts), nd(counts), nd(rng.uniform(0, 1, (r, 3))),
              nd(rng.uniform(0, 1, (r, 3)))]
    weight = 0.625

    def loss(sig, grad=None):
        pieces = zeros((r, render.PIECES + 2, 4))
        render.composite_train_pieces(nd(sig), *colour, zeros((s,)), zeros((s, 3)), zeros((r, 3)), zeros((r,)),
                                      pieces, r, t_stop)
        sums = zeros((r, render.PIECES + 1, 2))
        capped_distortion_pieces.capped_distortion_backward_pieces(
            nd(sig), *fixed, pieces, grad if grad is not None else zeros((s,)), zeros((s,)), zeros((s,)), sums, r,
            weight, cap)
        return capped_distortion_pieces.loss(sums, r, weight)

    one_thread = zeros((s,))
    want = capped_distortion.capped_distortion_backward(nd(sigma), *fixed, one_thread, zeros((s,)), zeros((s,)), r,
                                                        t_stop, weight, cap)
    got = zeros((s,))
    assert loss(sigma, got) == pytest.approx(want, rel=1e-9)
    assert rel_error(got.to_numpy(), one_thread.to_numpy()) < 1e-9
    _check_sigma_gradient(loss, sigma, t_stop)


@pytest.mark.parametrize("t_stop", [0.0, 1e-3])
def test_opacity_prior_backward(t_stop):
    from kernels.nerf import opacity_prior

    starts, counts, sigma, delta, per_ray = _packed_rays(6, [7, 0, 1, 10], t_stop)
    s, r = len(sigma), len(counts)
    fixed = [nd(delta), nd(starts), nd(counts)]
    weight = 0.375

    def loss(sig, grad=None):
        return opacity_prior.opacity_prior_backward(nd(sig), *fixed, grad if grad is not None else zeros((s,)), r,
                                                    t_stop, weight)

    # The prior against its definition: every sample's opacity up to its ray's stopping point.
    expected = sum(alpha.sum() for _, _, alpha in per_ray)
    assert loss(sigma) == pytest.approx(weight * expected / r, rel=1e-12)
    _check_sigma_gradient(loss, sigma, t_stop)


@pytest.mark.parametrize("hidden,major,fused,levels_scaled", [
    (4, False, False, False), pytest.param(20, False, False, False, marks=pytest.mark.slow), (20, True, False, False),
    (4, False, True, False), pytest.param(20, False, True, False, marks=pytest.mark.slow), (4, False, False, True),
    (4, False, True, True)])
def test_full_loss_backward_through_field_and_renderer(hidden, major, fused, levels_scaled):
    # narrow and wide layers; both layouts; layer by layer and per sample (mlp_fused); with the
    # coarse-to-fine level weights (kernels/nerf/level_weights.py)
    """Pixels from a whole field (hash grid, both MLPs, activations) through volume rendering
    and the MSE loss, differentiated with respect to every parameter."""
    from kernels.nerf import render
    from pipeline.nerf.field import PARAM_NAMES, FieldConfig, NerfField

    rng = np.random.default_rng(4)
    cfg = FieldConfig(levels=2, features=2, log2_table=5, base_resolution=2, max_resolution=5, hidden=hidden)
    counts = np.array([4, 3], np.int32)
    starts = np.array([0, 4], np.int32)
    s, r = 7, 2
    field = NerfField(cfg, max_samples=s, dtype=ti.f64, seed=5)
    field.major = major  # the GPU's layout of the weights, on the CPU
    field.fused = fused
    if levels_scaled:
        field.set_level_weights(np.array([1.0, 0.3]))
    # Bigger parameters than the initial ones, so every path carries gradient.
    for name in PARAM_NAMES:
        shape = field.params[name].shape
        field.params[name].from_numpy(rng.normal(scale=0.6, size=shape))
    points = nd(rng.uniform(0.05, 0.95, (s, 3)))
    d = rng.normal(size=(s, 3))
    dirs = nd(d / np.linalg.norm(d, axis=1, keepdims=True))
    delta = nd(rng.uniform(0.05, 0.2, s))
    bg = nd(rng.uniform(size=(r, 3)))
    target = nd(rng.uniform(size=(r, 3)))
    ray_loss = zeros((r,))
    g_sigma, g_rgb, g_bg = zeros((s,)), zeros((s, 3)), zeros((r, 3))
    st, ct = nd(starts), nd(counts)

    def loss_value():
        sigma, rgb = field.forward(points, dirs, s)
        render.composite_train(sigma, rgb, delta, st, ct, bg, target, g_sigma, g_rgb, g_bg, ray_loss, r, 0.0)
        return float(ray_loss.to_numpy().sum())

    loss_value()
    field.zero_grad()
    field.chunks = 2
    field.backward(points, g_sigma, g_rgb, s, density_clamp=1e30)
    for name in PARAM_NAMES:
        values = field.params[name].to_numpy()

        def loss(v, name=name):
            field.params[name].from_numpy(v)
            return loss_value()

        fd = finite_difference(loss, values.copy())
        field.params[name].from_numpy(values)
        analytic = field.grads[name].to_numpy()
        assert np.linalg.norm(fd) > 0, name
        assert rel_error(analytic, fd) < TOL, name


def test_environment_map_backward():
    from kernels.nerf import envmap

    rng = np.random.default_rng(6)
    n, h, w = 9, 4, 8
    d = rng.normal(size=(n, 3))
    d[0] = [-1.0, 1e-9, 0.1]  # across the u seam
    dirs = nd(d / np.linalg.norm(d, axis=1, keepdims=True))
    tex = rng.normal(size=(h, w, 3))
    weights = rng.normal(size=(n, 3))
    out = zeros((n, 3))

    def loss(t):
        envmap.env_forward(dirs, nd(t), out, n)
        return float((out.to_numpy() * weights).sum())

    grad = zeros((h, w, 3))
    envmap.env_backward(dirs, nd(weights), grad, n)
    assert rel_error(grad.to_numpy(), finite_difference(loss, tex.copy())) < TOL


def test_near_camera_gradient_scaling():
    """Not a gradient of the loss but a deliberate reweighting of it: each sample's density and
    colour gradients times min(1, (t / d)^2), untouched beyond d and past n_samples."""
    from kernels.nerf import gradient_scaling

    rng = np.random.default_rng(3)
    n, d = 8, 0.4
    t = np.array([0.0, 0.1, 0.2, 0.39, 0.4, 0.6, 0.05, 1.0])
    gs, gr = rng.normal(size=n), rng.normal(size=(n, 3))
    s_nd, r_nd = nd(gs), nd(gr)
    gradient_scaling.scale_near_camera(nd(t), s_nd, r_nd, n - 1, d)
    k = np.minimum(1.0, (t / d) ** 2)
    k[n - 1] = 1.0  # past n_samples
    np.testing.assert_allclose(s_nd.to_numpy(), gs * k, rtol=1e-6)  # d passes as f32
    np.testing.assert_allclose(r_nd.to_numpy(), gr * k[:, None], rtol=1e-6)


def test_rays_leaving_through_the_box_floor_see_black():
    from kernels.nerf import envmap

    lo, hi = ti.math.vec3(-1.0, -1.0, 0.0), ti.math.vec3(1.0, 1.0, 1.0)
    o = np.array([[0.0, 0.0, 2.0],    # straight down through the box: out through the floor
                  [0.0, 0.0, 0.5],    # inside, going down at a slant: the floor first
                  [0.0, 0.0, 0.5],    # inside, nearly level: out through a side
                  [0.0, 0.0, 0.5],    # inside, going up: the top
                  [5.0, 0.0, 2.0],    # beside the box, going down: misses it
                  [1.5, 0.0, 2.0]])   # beside it, steeply down towards it: below the floor first
    d = np.array([[0.0, 0.0, -1.0], [0.3, 0.0, -1.0], [1.0, 0.0, -0.1], [0.2, 0.1, 1.0], [0.0, 0.0, -1.0],
                  [-0.1, 0.0, -1.0]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    values = nd(np.ones((6, 3)))
    envmap.zero_floor_rays(nd(o), nd(d), lo, hi, values, 6)
    np.testing.assert_array_equal(values.to_numpy()[:, 0], [0, 0, 1, 1, 1, 1])


def test_camera_twist_and_focal_backward():
    """The gradient with respect to each view's rigid correction and to the focal correction
    all views share (which moves each camera back along its axis, its dolly), from the gradients
    at the rays' samples and view directions, against finite differences of the corrections
    themselves."""
    from scipy.spatial.transform import Rotation

    from kernels.nerf import pose_gradient

    rng = np.random.default_rng(11)
    n_rays, views = 5, 2
    c2w = np.tile(np.eye(4), (views, 1, 1))
    c2w[:, :3, :3] = Rotation.random(views, random_state=3).as_matrix()
    c2w[:, :3, 3] = rng.normal(size=(views, 3))
    ray_view = np.array([0, 1, 1, 0, 1], np.int32)
    plane = rng.uniform(-0.6, 0.6, (n_rays, 2))  # (u - cx) / f and -(v - cy) / f of each ray's pixel
    counts = np.array([3, 0, 4, 2, 3], np.int32)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    n = int(counts.sum())
    ray_of = np.repeat(np.arange(n_rays), counts)
    ts = rng.uniform(0.1, 1.0, n)
    box_min, extent = np.array([-0.5, -0.4, -0.1]), np.array([1.0, 0.8, 0.3])
    a, b = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    near = 0.3
    pivot = np.array([0.0, 0.7])  # one camera turning about its centre, one about a point in front
    dolly = np.array([0.9, 0.4])  # how far each moves back as the focal length grows

    def directions(rho):
        w = np.concatenate([plane * np.exp(-rho), -np.ones((n_rays, 1))], axis=1)
        d = np.einsum("nij,nj->ni", c2w[ray_view, :3, :3], w)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def loss(x):
        xi, rho = x[:-1].reshape(views, 6), x[-1]
        turn = Rotation.from_rotvec(xi[:, :3]).as_matrix()
        z = c2w[:, :3, 2]
        turned = np.einsum("vij,vj->vi", turn, z)
        centres = c2w[:, :3, 3] + pivot[:, None] * (turned - z) + xi[:, 3:] + dolly[:, None] * (np.exp(rho) - 1) * turned
        d = np.einsum("nij,nj->ni", turn[ray_view[ray_of]], directions(rho)[ray_of])
        o = centres[ray_view[ray_of]] + near * d
        unit = (o + ts[:, None] * d - box_min) / extent
        return float((a * unit).sum() + (b * d).sum())

    grad, grad_focal = zeros((views, 6)), zeros((1,))
    pose_gradient.twist_backward(nd(directions(0.0)), nd(ts), nd(starts), nd(counts), nd(a), nd(b),
                                 ti.math.vec3(*(1.0 / extent)), near, nd(ray_view), nd(c2w), nd(pivot), nd(dolly), grad,
                                 grad_focal, n_rays)
    want = finite_difference(loss, np.zeros(views * 6 + 1))
    assert rel_error(grad.to_numpy().ravel(), want[:-1]) < TOL
    assert rel_error(grad_focal.to_numpy(), want[-1:]) < TOL


def test_focal_correction_scales_the_focal_lengths():
    from kernels.nerf import pose_gradient

    intr = np.array([[300.0, 310.0, 160.0, 120.0], [200.0, 200.0, 32.0, 24.0]])
    out = zeros((2, 4))
    pose_gradient.apply_focal(nd(intr), nd(np.array([0.1])), out)
    np.testing.assert_allclose(out.to_numpy(), intr * [np.exp(0.1), np.exp(0.1), 1, 1], rtol=1e-12)


def test_a_twist_moves_the_pose_as_its_gradient_assumes():
    """apply_twists turns each camera about its pivot, moves it and dollies it back as the focal
    length grows (exp(omega) R, c + pivot (exp(omega) - I) z + v + dolly (exp(rho) - 1)
    exp(omega) z): the correction twist_backward differentiates."""
    from scipy.spatial.transform import Rotation

    from kernels.nerf import pose_gradient

    rng = np.random.default_rng(2)
    c2w0 = np.tile(np.eye(4), (3, 1, 1))
    c2w0[:, :3, :3] = Rotation.random(3, random_state=4).as_matrix()
    c2w0[:, :3, 3] = rng.normal(size=(3, 3))
    twist = rng.normal(scale=0.3, size=(3, 6))
    twist[1, :3] = 1e-6  # the series branch
    pivot = np.array([0.0, 0.5, 2.0])
    dolly, rho = np.array([0.3, 0.0, 1.2]), 0.05
    out = zeros((3, 4, 4))
    pose_gradient.apply_twists(nd(c2w0), nd(twist), nd(pivot), nd(dolly), nd(np.array([rho])), out)
    rot = Rotation.from_rotvec(twist[:, :3]).as_matrix()
    want = c2w0.copy()
    want[:, :3, :3] = rot @ c2w0[:, :3, :3]
    centre = c2w0[:, :3, 3] - pivot[:, None] * c2w0[:, :3, 2]  # the point each camera turns about
    turned_z = np.einsum("vij,vj->vi", rot, c2w0[:, :3, 2])
    want[:, :3, 3] = (centre + np.einsum("vij,vj->vi", rot, c2w0[:, :3, 3] - centre) + twist[:, 3:]
                      + dolly[:, None] * (np.exp(rho) - 1) * turned_z)
    assert np.abs(out.to_numpy() - want).max() < 1e-9
