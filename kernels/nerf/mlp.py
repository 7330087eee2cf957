"""Fully connected layers without bias: forward, weight gradient, and the transpose through
which the input gradient runs as a forward pass (dx = dy W = linear_forward(dy, W^T)).

Shapes: x (n, k), w (j, k), y (n, j). The weight gradient sums over samples in `chunks` slices
in parallel and adds each slice's partial sum once (per-sample atomics on every weight are the
classic trap of a handwritten MLP backward).
"""

import taichi as ti


@ti.kernel
def linear_forward(x: ti.types.ndarray(), w: ti.types.ndarray(), y: ti.types.ndarray(), n: ti.i32, relu: ti.i32):
    outs, ins = w.shape[0], w.shape[1]
    for i, j in ti.ndrange(n, outs):
        s = 0.0
        for k in range(ins):
            s += w[j, k] * x[i, k]
        if relu != 0 and s < 0.0:
            s = 0.0
        y[i, j] = s


@ti.kernel
def relu_backward(y: ti.types.ndarray(), grad_y: ti.types.ndarray(), n: ti.i32):
    """Zero the gradient where the ReLU output was clamped (in place)."""
    for i, j in ti.ndrange(n, y.shape[1]):
        if y[i, j] <= 0.0:
            grad_y[i, j] = 0.0


@ti.kernel
def linear_backward_weight(grad_y: ti.types.ndarray(), x: ti.types.ndarray(), grad_w: ti.types.ndarray(),
                           scratch: ti.types.ndarray(), n: ti.i32, chunks: ti.i32):
    """grad_w += sum_i grad_y[i]^T x[i].

    First each (output, chunk) task sums its slice of samples into its own row of `scratch`
    (rows of x read contiguously, no atomics); then, after that loop has finished (Taichi runs a
    kernel's top-level loops one after the other), each weight adds up its `chunks` partials.
    scratch holds at least outs * chunks * ins values.
    """
    outs, ins = grad_w.shape[0], grad_w.shape[1]
    per = (n + chunks - 1) // chunks
    for j, c in ti.ndrange(outs, chunks):
        row = (j * chunks + c) * ins
        for k in range(ins):
            scratch[row + k] = 0.0
        for i in range(c * per, ti.min((c + 1) * per, n)):
            g = grad_y[i, j]
            if g != 0.0:
                for k in range(ins):
                    scratch[row + k] = scratch[row + k] + g * x[i, k]
    for j, k in ti.ndrange(outs, ins):
        s = 0.0
        for c in range(chunks):
            s += scratch[(j * chunks + c) * ins + k]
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
