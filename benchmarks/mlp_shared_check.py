"""The shared-memory networks (kernels/nerf/mlp_shared.py) against a float64 numpy model of the
same networks, whose backward is checked by finite differences here too, and timed against the
layer-by-layer path (pipeline/nerf/field.py on the GPU) and the per-sample kernels of
kernels/nerf/mlp_fused.py, at 2^18 samples.

    python benchmarks/mlp_shared_check.py [--arch cuda] [--samples 262144] [--repeats 50]

On a CPU (no shared memory) it checks the numpy model only. Prints one line per check and
timing; exits 1 when a check fails.
"""


import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

WIDTH, HIDDEN, GEO, COLOR_IN = 16, 32, 16, 32
CLAMP = 15.0
BLOCKS = (128, 64)
"""Threads a block tried (shared memory holds 2 x block x 32 floats beside the weights)."""


def sh16(d: np.ndarray) -> np.ndarray:
    """The 16 SH basis values the kernels use (kernels/nerf/sh.py), from Taichi on the host."""
    import taichi as ti

    from kernels.nerf.sh import sh_basis

    out = ti.ndarray(ti.f32, shape=(len(d), 16))
    dd = ti.ndarray(ti.f32, shape=d.shape)
    dd.from_numpy(d.astype(np.float32))

    @ti.kernel
    def basis(dirs: ti.types.ndarray(), o: ti.types.ndarray()):
        for i in range(dirs.shape[0]):
            b = sh_basis(dirs[i, 0], dirs[i, 1], dirs[i, 2])
            for k in ti.static(range(16)):
                o[i, k] = b[k]

    basis(dd, out)
    return out.to_numpy().astype(np.float64)


def model(enc, sh, W):
    """Forward in float64: every activation."""
    w1, w2, c1, c2, c3 = W
    za = enc @ w1.T
    a = np.maximum(za, 0)
    g = a @ w2.T
    ci = np.concatenate([g, sh], 1)
    zp = ci @ c1.T
    p = np.maximum(zp, 0)
    zq = p @ c2.T
    q = np.maximum(zq, 0)
    r = q @ c3.T
    return dict(d_hidden=a, geo=g, color_in=ci, c_hidden1=p, c_hidden2=q, sigma=np.exp(g[:, 0]),
                rgb=1 / (1 + np.exp(-r)), near_zero=np.min(np.abs(np.concatenate([za, zp, zq], 1)), 1))


def model_backward(acts, enc, W, grad_rgb, grad_sigma):
    w1, w2, c1, c2, c3 = W
    rgb = acts["rgb"]
    g3 = grad_rgb * rgb * (1 - rgb)
    gq = (g3 @ c3) * (acts["c_hidden2"] > 0)
    gp = (gq @ c2) * (acts["c_hidden1"] > 0)
    gg = (gp @ c1)[:, :GEO].copy()
    gg[:, 0] += grad_sigma * np.exp(np.minimum(acts["geo"][:, 0], CLAMP))
    ga = (gg @ w2) * (acts["d_hidden"] > 0)
    gx = ga @ w1
    grads = [ga.T @ enc, gg.T @ acts["d_hidden"], gp.T @ acts["color_in"], gq.T @ acts["c_hidden1"],
             g3.T @ acts["c_hidden2"]]
    return gx, grads


def loss(enc, sh, W, grad_rgb, grad_sigma):
    """The linear functional whose gradient the backward gives for these output gradients."""
    a = model(enc, sh, W)
    return float(np.sum(grad_rgb * a["rgb"]) + np.sum(grad_sigma * a["sigma"]))


def random_case(n, rng):
    enc = rng.uniform(-1, 1, (n, WIDTH)) * 0.5
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    shapes = [(HIDDEN, WIDTH), (GEO, HIDDEN), (HIDDEN, COLOR_IN), (HIDDEN, HIDDEN), (3, HIDDEN)]
    W = [rng.uniform(-1, 1, s) * np.sqrt(6 / sum(s)) for s in shapes]
    return enc, dirs, W, rng.normal(size=(n, 3)), rng.normal(size=n) * 0.1


def check(name, got, want, tol) -> bool:
    err = float(np.max(np.abs(got - want)) / max(np.max(np.abs(want)), 1e-12))
    ok = err < tol
    print(f"{'ok ' if ok else 'BAD'} {name}: max error {err:.2e} of the largest value (tolerance {tol:g})", flush=True)
    return ok


def finite_differences(rng, sh_of) -> bool:
    """The numpy backward against central differences of the loss, every input and weight."""
    n = 24
    enc, dirs, W, grad_rgb, grad_sigma = random_case(n, rng)
    sh = sh_of(dirs)
    acts = model(enc, sh, W)
    gx, grads = model_backward(acts, enc, W, grad_rgb, grad_sigma)
    eps, ok = 1e-6, True
    fd = np.zeros_like(enc)
    for idx in np.ndindex(enc.shape):
        e = enc.copy(); e[idx] += eps
        up = loss(e, sh, W, grad_rgb, grad_sigma)
        e[idx] -= 2 * eps
        fd[idx] = (up - loss(e, sh, W, grad_rgb, grad_sigma)) / (2 * eps)
    ok &= check("numpy backward, encoding gradient vs finite differences", gx, fd, 1e-5)
    for li, name in enumerate(("W1", "W2", "C1", "C2", "C3")):
        fd = np.zeros_like(W[li])
        for idx in np.ndindex(W[li].shape):
            Wp = [w.copy() for w in W]; Wp[li][idx] += eps
            up = loss(enc, sh, Wp, grad_rgb, grad_sigma)
            Wp[li][idx] -= 2 * eps
            fd[idx] = (up - loss(enc, sh, Wp, grad_rgb, grad_sigma)) / (2 * eps)
        ok &= check(f"numpy backward, {name} gradient vs finite differences", grads[li], fd, 1e-5)
    return ok


def timed(fn, repeats: int) -> float:
    import taichi as ti

    fn(); ti.sync()
    times = []
    for _ in range(repeats):
        t = time.perf_counter(); fn(); ti.sync(); times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--arch", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--samples", type=int, default=2 ** 18)
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    import taichi as ti

    ti.init(arch=ti.cuda if args.arch == "cuda" else ti.cpu, offline_cache=True, log_level=ti.ERROR,
            default_fp=ti.f32)
    rng = np.random.default_rng(0)
    ok = finite_differences(rng, sh16)
    ok &= layered_matches_model(rng)
    if args.arch != "cuda":
        print("no CUDA: the shared-memory kernels need it; numpy model checked only")
        return 0 if ok else 1

    from kernels.nerf import mlp_fused, mlp_shared

    def nd(a, dtype=np.float32):
        x = ti.ndarray(ti.f32, shape=a.shape)
        x.from_numpy(np.ascontiguousarray(a, dtype))
        return x

    def zeros(*shape):
        x = ti.ndarray(ti.f32, shape=shape)
        x.fill(0)
        return x

    for n in (args.samples - 37, args.samples):  # one count not a multiple of the block
        enc, dirs, W, grad_rgb, grad_sigma = random_case(n, rng)
        W32 = [w.astype(np.float32).astype(np.float64) for w in W]
        enc32 = enc.astype(np.float32).astype(np.float64)
        sh = sh16(dirs)
        ref = model(enc32, sh, W32)
        # Samples with a ReLU input within 1e-5 of zero get no output gradient: float32 may put
        # them on the other side of the ReLU than float64 does, and gate them otherwise.
        near = ref["near_zero"] < 1e-5
        grad_rgb[near], grad_sigma[near] = 0, 0
        gx_ref, grads_ref = model_backward(ref, enc32, W32, grad_rgb.astype(np.float32), grad_sigma.astype(np.float32))
        print(f"    n={n}: {int(near.sum())} samples near a ReLU's kink left without output gradient", flush=True)
        t_enc, t_dirs = nd(enc), nd(dirs)
        t_W = [nd(w) for w in W]
        out = {"sigma": zeros(n), "rgb": zeros(n, 3)}

        def fwd(block=mlp_shared.BLOCK):
            mlp_shared.forward(t_enc, t_dirs, *t_W, out["sigma"], out["rgb"], n, WIDTH, HIDDEN, block)

        t_grgb, t_gsig = nd(grad_rgb), nd(grad_sigma)
        g_enc = zeros(n, WIDTH)
        partials = zeros(mlp_shared.blocks(n, min(BLOCKS)), mlp_shared.weight_count(WIDTH, HIDDEN))
        parts = zeros(mlp_shared.PARTS, mlp_shared.weight_count(WIDTH, HIDDEN))
        g_W = [zeros(*w.shape) for w in W]

        def bwd(block=mlp_shared.BLOCK):
            mlp_shared.backward(t_grgb, t_gsig, t_enc, t_dirs, *t_W, g_enc, partials, n, CLAMP, WIDTH, HIDDEN, block)
            mlp_shared.reduce_partials(partials, parts, n, *g_W, block=block)

        for block in BLOCKS:
            t0 = time.perf_counter()
            fwd(block); ti.sync()
            first_fwd = time.perf_counter() - t0
            for k in ("rgb", "sigma"):
                ok &= check(f"n={n} block {block} forward {k}", out[k].to_numpy(), ref[k], 1e-4)
            for g in g_W:
                g.fill(0)
            t0 = time.perf_counter()
            bwd(block); ti.sync()
            if n == args.samples - 37:
                print(f"    block {block}: first forward {first_fwd:.2f} s, first backward "
                      f"{time.perf_counter() - t0:.2f} s (compiling, or loading the offline cache)", flush=True)
            ok &= check(f"n={n} block {block} backward g_enc", g_enc.to_numpy(), gx_ref, 1e-4)
            for name, g, want in zip(("W1", "W2", "C1", "C2", "C3"), g_W, grads_ref):
                ok &= check(f"n={n} block {block} backward {name} gradient", g.to_numpy(), want, 1e-4)
        runs = []
        for _ in range(2):
            for g in g_W:
                g.fill(0)
            bwd(); ti.sync()
            runs.append([g.to_numpy() for g in g_W])
        same = all(np.array_equal(a, b) for a, b in zip(*runs))
        print(f"{'ok ' if same else 'BAD'} n={n} the weight gradients repeat bit for bit", flush=True)
        ok &= same

    # Timing at n = samples, against the per-sample kernels and the layer-by-layer path.
    n = args.samples
    shared = {block: (timed(lambda: fwd(block), args.repeats), timed(lambda: bwd(block), args.repeats))
              for block in BLOCKS}
    out.update({k: zeros(n, s) for k, s in (("d_hidden", HIDDEN), ("geo", GEO), ("color_in", COLOR_IN),
                                           ("c_hidden1", HIDDEN), ("c_hidden2", HIDDEN))})  # mlp_fused's activations
    fused_args = (out["rgb"], t_grgb, out["geo"], t_gsig, out["d_hidden"], out["c_hidden1"], out["c_hidden2"], *t_W)
    g_buf = {k: zeros(n, s) for k, s in (("g_raw3", 3), ("g_h2", HIDDEN), ("g_h1", HIDDEN), ("g_geo", GEO),
                                        ("g_dh", HIDDEN), ("g_enc", WIDTH))}
    fused_fwd = timed(lambda: mlp_fused.forward(t_enc, t_dirs, *t_W, out["d_hidden"], out["geo"], out["color_in"],
                                                out["c_hidden1"], out["c_hidden2"], out["sigma"], out["rgb"], n,
                                                WIDTH, HIDDEN), args.repeats)
    fused_bwd = timed(lambda: mlp_fused.backward_inputs(*fused_args, g_buf["g_raw3"], g_buf["g_h2"], g_buf["g_h1"],
                                                        g_buf["g_geo"], g_buf["g_dh"], g_buf["g_enc"], n, CLAMP,
                                                        WIDTH, HIDDEN), args.repeats)
    layered_fwd, layered_bwd = _layered_times(n, enc, dirs, W, grad_rgb, grad_sigma, args.repeats)
    flop = 2 * n * (HIDDEN * WIDTH + GEO * HIDDEN + HIDDEN * COLOR_IN + HIDDEN * HIDDEN + 3 * HIDDEN)
    back_flop = flop + 2 * n * (3 * HIDDEN + HIDDEN * HIDDEN + HIDDEN * GEO + GEO * HIDDEN + HIDDEN * WIDTH)
    print(f"networks at {n} samples, ms (TFLOP/s of the networks' own arithmetic; the shared backward also "
          "evaluates the forward again):")
    rows = [(f"shared, {block} a block", f, b) for block, (f, b) in shared.items()]
    rows += [("layer by layer (the default)", layered_fwd, layered_bwd),
             ("per-sample mlp_fused (input chain only)", fused_fwd, fused_bwd)]
    for name, f, b in rows:
        print(f"  {name}: forward {f:.3f} ({flop / f / 1e9:.1f}), backward {b:.3f} ({back_flop / b / 1e9:.1f}), "
              f"both {f + b:.3f} ms", flush=True)
    return 0 if ok else 1


def _layered_field(n, enc, dirs, W, grad_rgb, grad_sigma):
    """pipeline/nerf/field.py's networks on these weights and encodings (the encoding itself
    bypassed), with what its forward and backward take."""
    import taichi as ti

    import pipeline.nerf.field as F

    field = F.NerfField(F.FieldConfig(levels=8, features=2, hidden=HIDDEN), n)
    field.shared = False  # the layer-by-layer path, which CUDA otherwise leaves for mlp_shared
    for name, w in zip(F.PARAM_NAMES[1:], W):
        field.params[name].from_numpy(w.astype(np.float32))
    field.enc.from_numpy(enc.astype(np.float32))
    field._encode = lambda points, count: None
    arrays = []
    for a in (dirs, grad_rgb, grad_sigma):
        x = ti.ndarray(ti.f32, shape=a.shape)
        x.from_numpy(a.astype(np.float32))
        arrays.append(x)
    points = ti.ndarray(ti.f32, shape=(n, 3))
    points.fill(0.5)
    return field, points, *arrays


def layered_matches_model(rng) -> bool:
    """The numpy model is the field's: the layer-by-layer path's outputs and weight gradients."""
    import pipeline.nerf.field as F

    n = 300
    enc, dirs, W, grad_rgb, grad_sigma = random_case(n, rng)
    field, points, d, g_rgb, g_sig = _layered_field(n, enc, dirs, W, grad_rgb, grad_sigma)
    sigma, rgb = field.forward(points, d, n)
    W32 = [w.astype(np.float32).astype(np.float64) for w in W]
    ref = model(enc.astype(np.float32).astype(np.float64), sh16(dirs), W32)
    ok = check("layer-by-layer path's rgb vs the numpy model", rgb.to_numpy(), ref["rgb"], 1e-4)
    ok &= check("layer-by-layer path's sigma vs the numpy model", sigma.to_numpy(), ref["sigma"], 1e-4)
    field.zero_grad()
    encode_backward = F.hashgrid.encode_backward
    F.hashgrid.encode_backward = lambda *a, **k: None
    try:
        field.backward(points, g_sig, g_rgb, n, density_clamp=CLAMP)
    finally:
        F.hashgrid.encode_backward = encode_backward
    gx, grads = model_backward(ref, enc.astype(np.float32).astype(np.float64), W32, grad_rgb.astype(np.float32),
                               grad_sigma.astype(np.float32))
    ok &= check("layer-by-layer path's g_enc vs the numpy model", field.g_enc.to_numpy()[:n], gx, 1e-4)
    for name, want in zip(F.PARAM_NAMES[1:], grads):
        ok &= check(f"layer-by-layer path's {name} gradient vs the numpy model", field.grads[name].to_numpy(), want,
                    1e-4)
    return ok


def _layered_times(n, enc, dirs, W, grad_rgb, grad_sigma, repeats):
    """The default GPU path's networks (pipeline/nerf/field.py), the encoding left out."""
    import pipeline.nerf.field as F

    field, points, d, g_rgb, g_sig = _layered_field(n, enc, dirs, W, grad_rgb, grad_sigma)
    encode_backward = F.hashgrid.encode_backward
    F.hashgrid.encode_backward = lambda *a, **k: None
    try:
        f = timed(lambda: field.forward(points, d, n), repeats)
        b = timed(lambda: field.backward(points, g_sig, g_rgb, n), repeats)
    finally:
        F.hashgrid.encode_backward = encode_backward
    return f, b


if __name__ == "__main__":
    sys.exit(main())
