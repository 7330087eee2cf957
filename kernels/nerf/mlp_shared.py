"""The field's two networks per sample with every weight in the block's shared memory, for CUDA:
one forward kernel, and one backward kernel that runs the input-gradient chain and sums each
block's weight gradients there, in the spirit of tiny-cuda-nn's fully fused MLP.

Networks (as kernels/nerf/mlp_fused.py): enc -> relu(W1 .) -> W2 . = geo (16), sigma =
exp(geo[0]); color_in = [geo, SH(dir)] -> relu(C1 .) -> relu(C2 .) -> C3 . -> sigmoid = rgb.

A block is BLOCK threads, one sample each. Both kernels first copy the five matrices (3168
values at hidden 32) into shared memory, where every thread of a warp reads the same weight at
the same time (a broadcast, no bank conflicts). The forward writes sigma and rgb only; the
backward evaluates the networks again (its sample's activations stay in the thread) and then,
layer by layer from the colour output down: each thread computes its sample's gradient at the
layer's output, the block puts those gradients and the layer's inputs in shared memory, and each
thread sums a few of the layer's J x K weight gradients over the block's samples (dW[j, k] =
sum_i g[i, j] x[i, k]), one partial per block in `partials` (blocks, weights). reduce_partials
adds the blocks' partials into the gradients in a fixed order (two passes, PARTS blocks apart),
so a step's gradients repeat exactly, as the layer-by-layer path's do. Neither activations nor
per-sample weight gradients go to memory: only g_enc, which the hash encoding's backward needs.

The loops over a layer's inputs are unrolled (ti.static), so that a sample's inputs to a layer
sit in registers for all its outputs; the loops over its outputs are not, which keeps compiling
short. In the weight gradients each thread holds a few outputs' sums of one input.

Flat weight order, row-major each: W1 (hidden, width), W2 (16, hidden), C1 (hidden, 32),
C2 (hidden, hidden), C3 (3, hidden). Needs Taichi's CUDA backend (block shared memory).
"""

import taichi as ti

from kernels.launch import kernel
from kernels.nerf.sh import sh_basis

BLOCK = 128
"""Threads (samples) per block."""
GEO = 16
COLOR_IN = 32
PARTS = 32
"""Partial sums per weight in the first pass of reduce_partials."""


def offsets(width: int, hidden: int) -> tuple[int, int, int, int, int, int]:
    """Where W1, W2, C1, C2 and C3 start in the flat weight order, and where it ends."""
    sizes = (hidden * width, GEO * hidden, hidden * COLOR_IN, hidden * hidden, 3 * hidden)
    starts = [0]
    for size in sizes:
        starts.append(starts[-1] + size)
    return tuple(starts)


def weight_count(width: int, hidden: int) -> int:
    """Values in the five matrices."""
    return offsets(width, hidden)[-1]


def fits(width: int, hidden: int, color_in: int) -> bool:
    """Whether networks of these sizes fit these kernels: the colour network's input as here,
    every layer's inputs a divisor of the block, and the weights with two (block, COLOR_IN)
    tiles within 48 KiB of shared memory."""
    shared_bytes = 4 * (weight_count(width, hidden) + 2 * BLOCK * COLOR_IN)
    return (color_in == COLOR_IN and width <= COLOR_IN and hidden <= COLOR_IN and BLOCK % width == 0
            and BLOCK % hidden == 0 and shared_bytes <= 48 * 1024)


def blocks(n: int, block: int = BLOCK) -> int:
    return (n + block - 1) // block


@ti.func
def _stage(sw: ti.template(), w: ti.template(), offset: ti.template(), rows: ti.template(), cols: ti.template(),
           t: ti.i32, block: ti.template()):
    """Copy matrix w (rows, cols) into sw[offset:], the block's threads side by side."""
    for r in range((rows * cols + block - 1) // block):
        e = r * block + t
        if e < rows * cols:
            sw[offset + e] = w[e // cols, e % cols]


@ti.func
def _stage_all(sw: ti.template(), w1: ti.template(), w2: ti.template(), c1: ti.template(), c2: ti.template(),
               c3: ti.template(), width: ti.template(), hidden: ti.template(), t: ti.i32, block: ti.template()):
    o_w2, o_c1, o_c2, o_c3 = ti.static(*offsets(width, hidden)[1:5])
    _stage(sw, w1, 0, hidden, width, t, block)
    _stage(sw, w2, o_w2, GEO, hidden, t, block)
    _stage(sw, c1, o_c1, hidden, COLOR_IN, t, block)
    _stage(sw, c2, o_c2, hidden, hidden, t, block)
    _stage(sw, c3, o_c3, 3, hidden, t, block)


@ti.func
def _dense(sw: ti.template(), offset: ti.template(), x, ins: ti.template(), outs: ti.template(),
           relu: ti.template()):
    """y = W x (then ReLU), W (outs, ins) at sw[offset:]."""
    y = ti.Vector.zero(ti.f32, outs)
    for j in range(outs):
        s = 0.0
        for k in ti.static(range(ins)):
            s += sw[offset + j * ins + k] * x[k]
        if ti.static(relu):
            s = ti.max(s, 0.0)
        y[j] = s
    return y


@ti.func
def _dense_transposed(sw: ti.template(), offset: ti.template(), g, outs: ti.template(), ins: ti.template()):
    """x = W^T g, W (outs, ins) at sw[offset:]."""
    x = ti.Vector.zero(ti.f32, ins)
    for j in range(outs):
        gj = g[j]
        for k in ti.static(range(ins)):
            x[k] += sw[offset + j * ins + k] * gj
    return x


@ti.func
def _row(a: ti.template(), i: ti.i32, count: ti.template(), live: ti.i32):
    """Row i of a as a vector of `count`, zeros for a padding thread (live false)."""
    v = ti.Vector.zero(ti.f32, count)
    if live:
        for k in range(count):
            v[k] = a[i, k]
    return v


@ti.func
def _gated(g, relu_out, width: ti.template()):
    """The ReLU's backward: g zeroed where the forward's output was clamped."""
    for k in ti.static(range(width)):
        if relu_out[k] <= 0.0:
            g[k] = 0.0
    return g


@ti.func
def _networks(sw: ti.template(), enc: ti.template(), dirs: ti.template(), i: ti.i32, live: ti.i32,
              width: ti.template(), hidden: ti.template()):
    """Sample i's activations through both networks (zeros for a padding thread, live false):
    the density network's hidden layer a and output g (raw density g[0]), the colour network's
    input ci, hidden layers p and q and raw colour r."""
    o_w2, o_c1, o_c2, o_c3 = ti.static(*offsets(width, hidden)[1:5])
    x = _row(enc, i, width, live)
    a = _dense(sw, 0, x, width, hidden, True)
    g = _dense(sw, o_w2, a, hidden, GEO, False)
    ci = ti.Vector.zero(ti.f32, COLOR_IN)
    if live:
        basis = sh_basis(dirs[i, 0], dirs[i, 1], dirs[i, 2])
        for k in ti.static(range(16)):
            ci[GEO + k] = basis[k]
    for k in ti.static(range(GEO)):
        ci[k] = g[k]
    p = _dense(sw, o_c1, ci, COLOR_IN, hidden, True)
    q = _dense(sw, o_c2, p, hidden, hidden, True)
    r = _dense(sw, o_c3, q, hidden, 3, False)
    return x, a, g, ci, p, q, r


@kernel
def forward(enc: ti.types.ndarray(), dirs: ti.types.ndarray(), w1: ti.types.ndarray(), w2: ti.types.ndarray(),
            c1: ti.types.ndarray(), c2: ti.types.ndarray(), c3: ti.types.ndarray(), sigma: ti.types.ndarray(),
            rgb: ti.types.ndarray(), n: ti.i32, width: ti.template(), hidden: ti.template(),
            block: ti.template()):
    """sigma (n,) and rgb (n, 3) only: the backward computes the activations again rather than
    read them from memory, where a sample's row of each would be written one value at a time
    (a warp's stores scattered over 32 rows); `block`: threads a block (BLOCK unless timing
    others)."""
    total = ti.static(offsets(width, hidden)[-1])
    ti.loop_config(block_dim=block)
    for i in range((n + block - 1) // block * block):
        t = i % block
        sw = ti.simt.block.SharedArray((total,), ti.f32)
        _stage_all(sw, w1, w2, c1, c2, c3, width, hidden, t, block)
        ti.simt.block.sync()
        if i < n:
            x, a, g, ci, p, q, r = _networks(sw, enc, dirs, i, 1, width, hidden)
            sigma[i] = ti.exp(g[0])
            for k in ti.static(range(3)):
                rgb[i, k] = 1.0 / (1.0 + ti.exp(-r[k]))


@ti.func
def _block_weight_grad(sg: ti.template(), sx: ti.template(), partials: ti.template(), b: ti.i32,
                       offset: ti.template(), outs: ti.template(), ins: ti.template(), t: ti.i32,
                       block: ti.template()):
    """Each of the layer's outs x ins weight gradients summed over the block's samples, the
    gradients at its output in sg (block, COLOR_IN) and its inputs in sx, into partials[b].
    Thread t sums the weights (j0 + r, k), r < rows, of one input k = t % ins: per sample one
    load of the input feeds `rows` products, whose output gradients lie side by side."""
    groups = ti.static(block // ins)
    rows = ti.static((outs + groups - 1) // groups)
    ti.static_assert(block % ins == 0 and groups * rows <= COLOR_IN)
    k = t % ins
    j0 = (t // ins) * rows
    acc = ti.Vector.zero(ti.f32, rows)
    for m in range(block):
        xk = sx[m * COLOR_IN + k]
        for r in ti.static(range(rows)):
            acc[r] += sg[m * COLOR_IN + j0 + r] * xk
    for r in ti.static(range(rows)):
        if j0 + r < outs:
            partials[b, offset + (j0 + r) * ins + k] = acc[r]


@ti.func
def _layer_weight_grad(sg: ti.template(), sx: ti.template(), g, x, outs: ti.template(), ins: ti.template(),
                       partials: ti.template(), b: ti.i32, offset: ti.template(), t: ti.i32, block: ti.template()):
    """One layer's weight gradients summed over the block: this thread's gradient at the layer's
    output (g, outs) and input (x, ins) into shared memory (once every thread is done with what
    was there), then each thread's share of the sums (_block_weight_grad)."""
    ti.simt.block.sync()
    for k in range(outs):
        sg[t * COLOR_IN + k] = g[k]
    for k in range(ins):
        sx[t * COLOR_IN + k] = x[k]
    ti.simt.block.sync()
    _block_weight_grad(sg, sx, partials, b, offset, outs, ins, t, block)


@kernel
def backward(grad_rgb: ti.types.ndarray(), grad_sigma: ti.types.ndarray(), enc: ti.types.ndarray(),
             dirs: ti.types.ndarray(), w1: ti.types.ndarray(), w2: ti.types.ndarray(), c1: ti.types.ndarray(),
             c2: ti.types.ndarray(), c3: ti.types.ndarray(), g_enc: ti.types.ndarray(), partials: ti.types.ndarray(),
             n: ti.i32, clamp: ti.f32, width: ti.template(), hidden: ti.template(), block: ti.template()):
    """g_enc (n, width), the gradient at the encoding, and each block's weight gradients in
    partials (blocks(n), weight_count) for reduce_partials, from the same encodings and
    directions as the forward's. The ReLUs' backward gates each hidden gradient where its
    forward output was clamped; the density's is grad_sigma exp(min(raw, clamp))
    (activations.density_and_color_input_backward)."""
    o_w2, o_c1, o_c2, o_c3, total = ti.static(*offsets(width, hidden)[1:])
    ti.loop_config(block_dim=block)
    for i in range((n + block - 1) // block * block):
        t = i % block
        b = i // block
        live = i < n
        sw = ti.simt.block.SharedArray((total,), ti.f32)
        sg = ti.simt.block.SharedArray((block * COLOR_IN,), ti.f32)
        sx = ti.simt.block.SharedArray((block * COLOR_IN,), ti.f32)
        _stage_all(sw, w1, w2, c1, c2, c3, width, hidden, t, block)
        ti.simt.block.sync()
        x, dh, geo, ci, h1, h2, raw = _networks(sw, enc, dirs, i, live, width, hidden)
        # C3: the colour output's gradient, against the second hidden layer's output.
        g3 = ti.Vector.zero(ti.f32, 3)
        if live:
            for c in ti.static(range(3)):
                v = 1.0 / (1.0 + ti.exp(-raw[c]))
                g3[c] = grad_rgb[i, c] * v * (1.0 - v)
        _layer_weight_grad(sg, sx, g3, h2, 3, hidden, partials, b, o_c3, t, block)
        gq = _gated(_dense_transposed(sw, o_c3, g3, 3, hidden), h2, hidden)
        # C2
        _layer_weight_grad(sg, sx, gq, h1, hidden, hidden, partials, b, o_c2, t, block)
        gp = _gated(_dense_transposed(sw, o_c2, gq, hidden, hidden), h1, hidden)
        # C1 (its input's gradient only in the geo half: the SH half is not a parameter's)
        _layer_weight_grad(sg, sx, gp, ci, hidden, COLOR_IN, partials, b, o_c1, t, block)
        gg = ti.Vector.zero(ti.f32, GEO)
        for j in range(hidden):
            gj = gp[j]
            for k in ti.static(range(GEO)):
                gg[k] += sw[o_c1 + j * COLOR_IN + k] * gj
        if live:
            gg[0] += grad_sigma[i] * ti.exp(ti.min(geo[0], clamp))
        # W2
        _layer_weight_grad(sg, sx, gg, dh, GEO, hidden, partials, b, o_w2, t, block)
        ga = _gated(_dense_transposed(sw, o_w2, gg, GEO, hidden), dh, hidden)
        # W1
        _layer_weight_grad(sg, sx, ga, x, hidden, width, partials, b, 0, t, block)
        gx = _dense_transposed(sw, 0, ga, hidden, width)
        if live:
            for k in range(width):
                g_enc[i, k] = gx[k]


@kernel
def _sum_parts(partials: ti.types.ndarray(), parts: ti.types.ndarray(), count: ti.i32):
    """parts[p, w] = sum of partials[b, w] over the blocks b = p, p + PARTS, ... < count."""
    for p, w in ti.ndrange(PARTS, partials.shape[1]):
        s = 0.0
        b = p
        while b < count:
            s += partials[b, w]
            b += PARTS
        parts[p, w] = s


@ti.func
def _add_into(parts: ti.template(), grad: ti.template(), offset: ti.i32, e: ti.i32):
    rows, cols = grad.shape[0], grad.shape[1]
    if e >= offset and e < offset + rows * cols:
        s = 0.0
        for p in range(PARTS):
            s += parts[p, e]
        grad[(e - offset) // cols, (e - offset) % cols] += s


@kernel
def _add_parts(parts: ti.types.ndarray(), g_w1: ti.types.ndarray(), g_w2: ti.types.ndarray(),
               g_c1: ti.types.ndarray(), g_c2: ti.types.ndarray(), g_c3: ti.types.ndarray()):
    o_w2 = g_w1.shape[0] * g_w1.shape[1]
    o_c1 = o_w2 + g_w2.shape[0] * g_w2.shape[1]
    o_c2 = o_c1 + g_c1.shape[0] * g_c1.shape[1]
    o_c3 = o_c2 + g_c2.shape[0] * g_c2.shape[1]
    for e in range(parts.shape[1]):
        _add_into(parts, g_w1, 0, e)
        _add_into(parts, g_w2, o_w2, e)
        _add_into(parts, g_c1, o_c1, e)
        _add_into(parts, g_c2, o_c2, e)
        _add_into(parts, g_c3, o_c3, e)


def reduce_partials(partials, parts, n: int, g_w1, g_w2, g_c1, g_c2, g_c3, block: int = BLOCK) -> None:
    """Add the first blocks(n, block) rows of partials (blocks, weights) into the five
    gradients; parts: (PARTS, weights) scratch."""
    _sum_parts(partials, parts, blocks(n, block))
    _add_parts(parts, g_w1, g_w2, g_c1, g_c2, g_c3)
