"""The field's output activations: density sigma = exp(raw) (unbounded above, so the depth
stage can threshold the raw value; the backward clamps the exponent like Instant-NGP's
trunc_exp for stability) and colour = sigmoid(raw)."""

import taichi as ti

from kernels.launch import kernel
from kernels.nerf.sh import sh_basis


@kernel
def density_forward(raw: ti.types.ndarray(), sigma: ti.types.ndarray(), n: ti.i32):
    """raw: (n, k), density from column 0."""
    for i in range(n):
        sigma[i] = ti.exp(raw[i, 0])


@kernel
def density_and_color_input(raw: ti.types.ndarray(), dirs: ti.types.ndarray(), sigma: ti.types.ndarray(),
                            color_in: ti.types.ndarray(), n: ti.i32):
    """The density network's outputs raw (n, k) into sigma = exp(raw[:, 0]) and, with the view
    directions' spherical harmonics (n, 16), the colour network's input color_in = [raw, SH(dir)]
    (n, k + 16), in one pass."""
    k = raw.shape[1]
    for i in range(n):
        sigma[i] = ti.exp(raw[i, 0])
        for c in range(k):
            color_in[i, c] = raw[i, c]
        basis = sh_basis(dirs[i, 0], dirs[i, 1], dirs[i, 2])
        for c in ti.static(range(16)):
            color_in[i, k + c] = basis[c]


@kernel
def density_and_color_input_backward(raw: ti.types.ndarray(), grad_sigma: ti.types.ndarray(),
                                     grad_color_in: ti.types.ndarray(), grad_raw: ti.types.ndarray(), n: ti.i32,
                                     clamp: ti.f32):
    """grad_raw = the colour input's gradient in its first k columns, plus grad_sigma *
    exp(min(raw, clamp)) in column 0 (the density; a large clamp gives the exact derivative)."""
    for i, c in ti.ndrange(n, grad_raw.shape[1]):
        g = grad_color_in[i, c]
        if c == 0:
            g += grad_sigma[i] * ti.exp(ti.min(raw[i, 0], clamp))
        grad_raw[i, c] = g


@kernel
def color_forward(raw: ti.types.ndarray(), rgb: ti.types.ndarray(), n: ti.i32):
    for i, ch in ti.ndrange(n, 3):
        rgb[i, ch] = 1.0 / (1.0 + ti.exp(-raw[i, ch]))


@kernel
def color_backward(rgb: ti.types.ndarray(), grad_rgb: ti.types.ndarray(), grad_raw: ti.types.ndarray(), n: ti.i32):
    for i, ch in ti.ndrange(n, 3):
        c = rgb[i, ch]
        grad_raw[i, ch] = grad_rgb[i, ch] * c * (1.0 - c)
