"""The field's output activations: density sigma = exp(raw) (unbounded above, so the depth
stage can threshold the raw value; the backward clamps the exponent like Instant-NGP's
trunc_exp for stability) and colour = sigmoid(raw)."""

import taichi as ti


@ti.kernel
def density_forward(raw: ti.types.ndarray(), sigma: ti.types.ndarray(), n: ti.i32):
    """raw: (n, k), density from column 0."""
    for i in range(n):
        sigma[i] = ti.exp(raw[i, 0])


@ti.kernel
def density_backward(raw: ti.types.ndarray(), grad_sigma: ti.types.ndarray(), grad_raw: ti.types.ndarray(),
                     n: ti.i32, clamp: ti.f32):
    """grad_raw[:, 0] += grad_sigma * exp(min(raw, clamp)) (added: the colour network also reads
    raw[:, 0]); a large clamp gives the exact derivative."""
    for i in range(n):
        grad_raw[i, 0] += grad_sigma[i] * ti.exp(ti.min(raw[i, 0], clamp))


@ti.kernel
def color_forward(raw: ti.types.ndarray(), rgb: ti.types.ndarray(), n: ti.i32):
    for i, ch in ti.ndrange(n, 3):
        rgb[i, ch] = 1.0 / (1.0 + ti.exp(-raw[i, ch]))


@ti.kernel
def color_backward(rgb: ti.types.ndarray(), grad_rgb: ti.types.ndarray(), grad_raw: ti.types.ndarray(), n: ti.i32):
    for i, ch in ti.ndrange(n, 3):
        c = rgb[i, ch]
        grad_raw[i, ch] = grad_rgb[i, ch] * c * (1.0 - c)
