"""Fully connected layers without bias: forward, weight gradient, and the transpose through
which the input gradient runs as a forward pass (dx = dy W = linear_forward(dy, W^T)).

Shapes: x (n, k), w (j, k), y (n, j). The input gradient runs as a forward pass through W^T with
the ReLU's backward fused in. The weight gradient sums over samples in `chunks` slices
in parallel and adds each slice's partial sum once (per-sample atomics on every weight are the
classic trap of a handwritten MLP backward).
"""

import taichi as ti


def linear_forward(x, w, y, n: int, relu: int) -> None:
    """y = x W^T (then ReLU when `relu`).

    Layers with a multiple of 4 outputs run register-blocked: each task computes a 4 x 4 tile
    (4 samples x 4 outputs) with 16 accumulators, reading each input once per 4 outputs and each
    weight once per 4 samples, 2-4x faster than one output per task on 2 x64 cores. Others
    (the 3 colour outputs) run one output per task: narrow inputs (up to 16) with the input row
    in registers, wider ones with the plain loop that LLVM vectorises."""
    _linear(x, w, y, n, relu, y, False)


def linear_backward_input(grad_y, w_t, grad_x, n: int, gate=None) -> None:
    """grad_x = grad_y W, run as a forward pass through w_t = W^T (rows of both operands read
    contiguously). With `gate`, the ReLU output this layer read, the gradient is zeroed where
    that output was clamped (the ReLU's backward, fused)."""
    _linear(grad_y, w_t, grad_x, n, 0, grad_x if gate is None else gate, gate is not None)


def _linear(x, w, y, n, relu, gate, gated) -> None:
    if w.shape[0] % 4 == 0:
        _linear_blocked(x, w, y, n, relu, gate, gated)
    elif w.shape[1] <= 16:
        _linear_narrow(x, w, y, n, relu, gate, gated, w.shape[1])
    else:
        _linear_wide(x, w, y, n, relu, gate, gated)


@ti.func
def _activate(s, i, j, relu: ti.i32, gate: ti.template(), gated: ti.template()):
    """The ReLU (forward) or the ReLU gate of the layer's input (input gradient) on output (i, j)."""
    if relu != 0 and s < 0.0:
        s = 0.0
    if ti.static(gated):
        if gate[i, j] <= 0.0:
            s = 0.0
    return s


@ti.kernel
def _linear_blocked(x: ti.types.ndarray(), w: ti.types.ndarray(), y: ti.types.ndarray(), n: ti.i32, relu: ti.i32,
                    gate: ti.types.ndarray(), gated: ti.template()):
    outs, ins = w.shape[0], w.shape[1]
    full = n // 4
    for ib, jb in ti.ndrange(full, outs // 4):
        acc = ti.Matrix.zero(float, 4, 4)
        for k in range(ins):
            for a in ti.static(range(4)):
                xa = x[ib * 4 + a, k]
                for t in ti.static(range(4)):
                    acc[a, t] += w[jb * 4 + t, k] * xa
        for a in ti.static(range(4)):
            for t in ti.static(range(4)):
                i, j = ib * 4 + a, jb * 4 + t
                y[i, j] = _activate(acc[a, t], i, j, relu, gate, gated)
    for r, j in ti.ndrange(n - full * 4, outs):  # the last n % 4 samples
        i = full * 4 + r
        s = 0.0
        for k in range(ins):
            s += w[j, k] * x[i, k]
        y[i, j] = _activate(s, i, j, relu, gate, gated)


@ti.kernel
def _linear_wide(x: ti.types.ndarray(), w: ti.types.ndarray(), y: ti.types.ndarray(), n: ti.i32, relu: ti.i32,
                 gate: ti.types.ndarray(), gated: ti.template()):
    outs, ins = w.shape[0], w.shape[1]
    for i, j in ti.ndrange(n, outs):
        s = 0.0
        for k in range(ins):
            s += w[j, k] * x[i, k]
        y[i, j] = _activate(s, i, j, relu, gate, gated)


@ti.kernel
def _linear_narrow(x: ti.types.ndarray(), w: ti.types.ndarray(), y: ti.types.ndarray(), n: ti.i32, relu: ti.i32,
                   gate: ti.types.ndarray(), gated: ti.template(), ins: ti.template()):
    outs = w.shape[0]
    for i in range(n):
        row = ti.Vector.zero(float, ins)
        for k in ti.static(range(ins)):
            row[k] = x[i, k]
        for j in range(outs):
            s = 0.0
            for k in ti.static(range(ins)):
                s += w[j, k] * row[k]
            y[i, j] = _activate(s, i, j, relu, gate, gated)


def linear_backward_weight(grad_y, x, grad_w, scratch, n: int, chunks: int) -> None:
    """grad_w += sum_i grad_y[i]^T x[i].

    Each (output, chunk) task sums its slice of samples into a register vector as wide as the
    input (the width is a compile-time constant, so the vector stays in registers: 2-3x faster
    than accumulating in memory), then stores it in its own row of `scratch`; after that loop
    has finished (Taichi runs a kernel's top-level loops one after the other), each weight adds
    up its `chunks` partials. No atomics. scratch holds at least outs * chunks * ins values.
    """
    ins = grad_w.shape[1]
    if ins <= 32:
        _linear_backward_weight(grad_y, x, grad_w, scratch, n, chunks, ins)
    else:  # wider inputs in blocks of 32: more unrolling only costs compile time
        _linear_backward_weight_wide(grad_y, x, grad_w, scratch, n, chunks, 32, ins % 32 == 0)


@ti.kernel
def _linear_backward_weight(grad_y: ti.types.ndarray(), x: ti.types.ndarray(), grad_w: ti.types.ndarray(),
                            scratch: ti.types.ndarray(), n: ti.i32, chunks: ti.i32, ins: ti.template()):
    outs = grad_w.shape[0]
    per = (n + chunks - 1) // chunks
    for j, c in ti.ndrange(outs, chunks):
        acc = ti.Vector.zero(float, ins)
        for i in range(c * per, ti.min((c + 1) * per, n)):
            g = grad_y[i, j]
            if g != 0.0:
                for k in ti.static(range(ins)):
                    acc[k] += g * x[i, k]
        row = (j * chunks + c) * ins
        for k in ti.static(range(ins)):
            scratch[row + k] = acc[k]
    _sum_slices(scratch, grad_w, chunks)


@ti.kernel
def _linear_backward_weight_wide(grad_y: ti.types.ndarray(), x: ti.types.ndarray(), grad_w: ti.types.ndarray(),
                                 scratch: ti.types.ndarray(), n: ti.i32, chunks: ti.i32, width: ti.template(),
                                 exact: ti.template()):
    """One task per (output, block of `width` inputs, slice); `exact`: the blocks tile the
    input, no bounds check."""
    outs, ins = grad_w.shape[0], grad_w.shape[1]
    blocks = (ins + width - 1) // width
    per = (n + chunks - 1) // chunks
    for j, b, c in ti.ndrange(outs, blocks, chunks):
        acc = ti.Vector.zero(float, width)
        first = b * width
        for i in range(c * per, ti.min((c + 1) * per, n)):
            g = grad_y[i, j]
            if g != 0.0:
                for k in ti.static(range(width)):
                    if ti.static(exact):
                        acc[k] += g * x[i, first + k]
                    elif first + k < ins:
                        acc[k] += g * x[i, first + k]
        row = (j * chunks + c) * ins + first
        for k in ti.static(range(width)):
            if ti.static(exact):
                scratch[row + k] = acc[k]
            elif first + k < ins:
                scratch[row + k] = acc[k]
    _sum_slices(scratch, grad_w, chunks)


@ti.func
def _sum_slices(scratch: ti.template(), grad_w: ti.template(), chunks: ti.i32):
    """grad_w += the sum over slices of the partials in scratch (a top-level loop of its own:
    Taichi runs a kernel's top-level loops one after the other)."""
    for j, k in ti.ndrange(grad_w.shape[0], grad_w.shape[1]):
        s = 0.0
        for c in range(chunks):
            s += scratch[(j * chunks + c) * grad_w.shape[1] + k]
        grad_w[j, k] = grad_w[j, k] + s


@ti.kernel
def copy_columns(src: ti.types.ndarray(), dst: ti.types.ndarray(), src_col: ti.i32, dst_col: ti.i32,
                 width: ti.i32, n: ti.i32):
    """dst[:, dst_col:dst_col + width] = src[:, src_col:src_col + width] (concatenating layer inputs)."""
    for i, k in ti.ndrange(n, width):
        dst[i, dst_col + k] = src[i, src_col + k]


@ti.kernel
def transpose(w: ti.types.ndarray(), wt: ti.types.ndarray()):
    """wt = w^T, so the input gradient dx = dy W runs as linear_forward(dy, W^T) with rows of
    both operands read contiguously."""
    for j, k in ti.ndrange(w.shape[0], w.shape[1]):
        wt[k, j] = w[j, k]
