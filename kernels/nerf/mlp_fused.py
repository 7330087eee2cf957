"""The field's two networks per sample in one kernel each way, the activations in registers:
an alternative to the layer-by-layer kernels of mlp.py for GPUs.

Forward, per sample: enc -> relu(W1 .) -> W2 . = geo (16), sigma = exp(geo[0]),
color_in = [geo, SH(dir)] -> relu(C1 .) -> relu(C2 .) -> C3 . -> sigmoid = rgb. It writes every
activation the backward needs (d_hidden, geo, color_in, c_hidden1, c_hidden2, rgb) once.

Backward, the input-gradient chain per sample: from grad_rgb and grad_sigma down to grad_enc,
writing the gradient at each layer's output (g_raw3, g_h2, g_h1, g_geo, g_dh) for the weight
gradients (mlp.linear_backward_weight sums those over samples) and g_enc for the encoding's
backward. Only the colour input's first 16 columns (geo) get a gradient: the SH half is not a
parameter's.

Weights are read as stored, W (outputs, inputs): every thread of a warp reads the same weight at
the same time, one load for the warp. Loops are plain loops over compile-time widths, which
LLVM unrolls where it pays; Taichi's own ti.static unrolling of the same networks took 73 s to
compile at hidden 32 on the CPU (these kernels: under 1 s).
"""

import taichi as ti

from kernels.launch import kernel
from kernels.nerf.sh import sh_basis

GEO = 16
COLOR_IN = 32


@ti.func
def _dense(w: ti.template(), x, ins: ti.template(), outs: ti.template(), relu: ti.template()):
    """y = W x (then ReLU), W (outs, ins) read as stored."""
    y = ti.Vector.zero(float, outs)
    for j in range(outs):
        s = 0.0
        for k in range(ins):
            s += w[j, k] * x[k]
        if ti.static(relu):
            s = ti.max(s, 0.0)
        y[j] = s
    return y


@ti.func
def _dense_transposed(w: ti.template(), g, outs: ti.template(), ins: ti.template()):
    """x = W^T g: the input gradient of y = W x, W (outs, ins) read as stored."""
    x = ti.Vector.zero(float, ins)
    for j in range(outs):
        gj = g[j]
        for k in range(ins):
            x[k] += w[j, k] * gj
    return x


@ti.func
def _relu_gate(g, relu_out: ti.template(), grad_out: ti.template(), i, width: ti.template()):
    """The ReLU's backward: g zeroed where the forward's output (row i of relu_out) was
    clamped; stored into row i of grad_out and returned."""
    for k in range(width):
        if relu_out[i, k] <= 0.0:
            g[k] = 0.0
        grad_out[i, k] = g[k]
    return g


@kernel
def forward(enc: ti.types.ndarray(), dirs: ti.types.ndarray(), w1: ti.types.ndarray(), w2: ti.types.ndarray(),
            c1: ti.types.ndarray(), c2: ti.types.ndarray(), c3: ti.types.ndarray(), d_hidden: ti.types.ndarray(),
            geo: ti.types.ndarray(), color_in: ti.types.ndarray(), c_hidden1: ti.types.ndarray(),
            c_hidden2: ti.types.ndarray(), sigma: ti.types.ndarray(), rgb: ti.types.ndarray(), n: ti.i32,
            width: ti.template(), hidden: ti.template()):
    """`width`: encoding features per sample (levels x features)."""
    for i in range(n):
        x = ti.Vector.zero(float, width)
        for k in range(width):
            x[k] = enc[i, k]
        a = _dense(w1, x, width, hidden, True)
        for k in range(hidden):
            d_hidden[i, k] = a[k]
        g = _dense(w2, a, hidden, GEO, False)
        sigma[i] = ti.exp(g[0])
        basis = sh_basis(dirs[i, 0], dirs[i, 1], dirs[i, 2])
        ci = ti.Vector.zero(float, COLOR_IN)
        for k in range(GEO):
            ci[k] = g[k]
            geo[i, k] = g[k]
        for k in ti.static(range(16)):
            ci[GEO + k] = basis[k]
        for k in range(COLOR_IN):
            color_in[i, k] = ci[k]
        p = _dense(c1, ci, COLOR_IN, hidden, True)
        for k in range(hidden):
            c_hidden1[i, k] = p[k]
        q = _dense(c2, p, hidden, hidden, True)
        for k in range(hidden):
            c_hidden2[i, k] = q[k]
        r = _dense(c3, q, hidden, 3, False)
        for k in range(3):
            rgb[i, k] = 1.0 / (1.0 + ti.exp(-r[k]))


@kernel
def backward_inputs(rgb: ti.types.ndarray(), grad_rgb: ti.types.ndarray(), geo: ti.types.ndarray(),
                    grad_sigma: ti.types.ndarray(), d_hidden: ti.types.ndarray(), c_hidden1: ti.types.ndarray(),
                    c_hidden2: ti.types.ndarray(), w1: ti.types.ndarray(), w2: ti.types.ndarray(),
                    c1: ti.types.ndarray(), c2: ti.types.ndarray(), c3: ti.types.ndarray(), g_raw3: ti.types.ndarray(),
                    g_h2: ti.types.ndarray(), g_h1: ti.types.ndarray(), g_geo: ti.types.ndarray(),
                    g_dh: ti.types.ndarray(), g_enc: ti.types.ndarray(), n: ti.i32, clamp: ti.f32,
                    width: ti.template(), hidden: ti.template()):
    """The ReLUs' backward gates each hidden gradient where its forward output was clamped; the
    density's is grad_sigma exp(min(raw, clamp)) (activations.density_and_color_input_backward)."""
    for i in range(n):
        g3 = ti.Vector.zero(float, 3)
        for c in range(3):
            v = rgb[i, c]
            g3[c] = grad_rgb[i, c] * v * (1.0 - v)
            g_raw3[i, c] = g3[c]
        gq = _dense_transposed(c3, g3, 3, hidden)
        gq = _relu_gate(gq, c_hidden2, g_h2, i, hidden)
        gp = _dense_transposed(c2, gq, hidden, hidden)
        gp = _relu_gate(gp, c_hidden1, g_h1, i, hidden)
        gg = ti.Vector.zero(float, GEO)  # the colour input's gradient, its geo half only
        for j in range(hidden):
            gj = gp[j]
            for k in range(GEO):
                gg[k] += c1[j, k] * gj
        gg[0] += grad_sigma[i] * ti.exp(ti.min(geo[i, 0], clamp))
        for k in range(GEO):
            g_geo[i, k] = gg[k]
        ga = _dense_transposed(w2, gg, GEO, hidden)
        ga = _relu_gate(ga, d_hidden, g_dh, i, hidden)
        gx = _dense_transposed(w1, ga, hidden, width)
        for k in range(width):
            g_enc[i, k] = gx[k]
