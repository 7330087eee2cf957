"""Adam over a parameter array of any shape, with Instant-NGP's settings as the host's defaults
(beta1 0.9, beta2 0.99, eps 1e-15). Entries whose gradient is exactly zero this step keep their
moments and value (hash-table entries no sample touched), as in Instant-NGP."""

import taichi as ti


@ti.kernel
def adam_step(param: ti.types.ndarray(), grad: ti.types.ndarray(), m: ti.types.ndarray(), v: ti.types.ndarray(),
              lr: ti.f32, beta1: ti.f32, beta2: ti.f32, eps: ti.f32, step: ti.i32, l2: ti.f32, skip_zero: ti.i32):
    c1 = 1.0 - ti.pow(beta1, step)
    c2 = 1.0 - ti.pow(beta2, step)
    for i in ti.grouped(param):
        g = grad[i]
        if skip_zero == 0 or g != 0.0:
            g += l2 * param[i]
            m[i] = beta1 * m[i] + (1.0 - beta1) * g
            v[i] = beta2 * v[i] + (1.0 - beta2) * g * g
            param[i] -= lr * (m[i] / c1) / (ti.sqrt(v[i] / c2) + eps)
