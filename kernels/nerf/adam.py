"""Adam over a parameter array, with Instant-NGP's settings as the host's defaults (beta1 0.9,
beta2 0.99, eps 1e-15). Entries whose gradient is exactly zero this step keep their moments and
value when `skip_zero` (hash-table entries no sample touched), as in Instant-NGP. The step also
zeroes the gradient, ready for the next backward pass (one pass over memory instead of two).

Hash tables (L, T, F), given with `rows`, run a kernel of their own: a level-and-entry loop
with the F features unrolled and no branch, 1.6x faster on 2 x64 cores than the generic
n-dimensional loop, which the small MLP weights and the environment map use. `rows` (L,) says
how many entries of each level are in use (a coarse level indexed densely needs fewer than T);
the rest are never read and are skipped.
"""

import taichi as ti

from kernels.launch import in_fives, kernel


def adam_step(param, grad, m, v, lr: float, beta1: float, beta2: float, eps: float, step: int, l2: float,
              skip_zero: bool, rows=None) -> None:
    c1 = 1.0 - beta1 ** step
    c2 = 1.0 - beta2 ** step
    if rows is not None:
        _adam_table(param, grad, m, v, rows, lr, beta1, beta2, eps, c1, c2, l2, int(skip_zero), param.shape[2])
    else:
        _adam_any(param, grad, m, v, lr, beta1, beta2, eps, c1, c2, l2, int(skip_zero))


def adam_matrices(params: list, grads: list, ms: list, vs: list, lr: float, beta1: float, beta2: float,
                  eps: float, step: int, l2: float) -> None:
    """Adam (no skipping) over several 2-D arrays, five a launch: the networks' weights take one
    launch a step instead of one each (a step is bound by its launches on a GPU)."""
    c1 = 1.0 - beta1 ** step
    c2 = 1.0 - beta2 ** step
    for count, arrays in in_fives(params, grads, ms, vs):
        _adam_five(*arrays, lr, beta1, beta2, eps, c1, c2, l2, count)


@ti.func
def _update(p, g, m, v, lr, beta1, beta2, eps, c1, c2, l2):
    g += l2 * p
    m = beta1 * m + (1.0 - beta1) * g
    v = beta2 * v + (1.0 - beta2) * g * g
    return p - lr * (m / c1) / (ti.sqrt(v / c2) + eps), m, v


@kernel
def _adam_any(param: ti.types.ndarray(), grad: ti.types.ndarray(), m: ti.types.ndarray(), v: ti.types.ndarray(),
              lr: ti.f32, beta1: ti.f32, beta2: ti.f32, eps: ti.f32, c1: ti.f32, c2: ti.f32, l2: ti.f32,
              skip_zero: ti.i32):
    for i in ti.grouped(param):
        g = grad[i]
        if skip_zero == 0 or g != 0.0:
            param[i], m[i], v[i] = _update(param[i], g, m[i], v[i], lr, beta1, beta2, eps, c1, c2, l2)
            grad[i] = 0.0


@kernel
def _adam_table(param: ti.types.ndarray(), grad: ti.types.ndarray(), m: ti.types.ndarray(), v: ti.types.ndarray(),
                rows: ti.types.ndarray(), lr: ti.f32, beta1: ti.f32, beta2: ti.f32, eps: ti.f32, c1: ti.f32, c2: ti.f32, l2: ti.f32,
                skip_zero: ti.i32, width: ti.template()):
    for l, t in ti.ndrange(param.shape[0], param.shape[1]):
        if t >= rows[l]:
            continue
        for f in ti.static(range(width)):
            g = grad[l, t, f]
            p, mi, vi = _update(param[l, t, f], g, m[l, t, f], v[l, t, f], lr, beta1, beta2, eps, c1, c2, l2)
            keep = skip_zero != 0 and g == 0.0
            param[l, t, f] = ti.select(keep, param[l, t, f], p)
            m[l, t, f] = ti.select(keep, m[l, t, f], mi)
            v[l, t, f] = ti.select(keep, v[l, t, f], vi)
            grad[l, t, f] = 0.0


@kernel
def _adam_five(p0: ti.types.ndarray(), p1: ti.types.ndarray(), p2: ti.types.ndarray(), p3: ti.types.ndarray(),
               p4: ti.types.ndarray(), g0: ti.types.ndarray(), g1: ti.types.ndarray(), g2: ti.types.ndarray(),
               g3: ti.types.ndarray(), g4: ti.types.ndarray(), m0: ti.types.ndarray(), m1: ti.types.ndarray(),
               m2: ti.types.ndarray(), m3: ti.types.ndarray(), m4: ti.types.ndarray(), v0: ti.types.ndarray(),
               v1: ti.types.ndarray(), v2: ti.types.ndarray(), v3: ti.types.ndarray(), v4: ti.types.ndarray(),
               lr: ti.f32, beta1: ti.f32, beta2: ti.f32, eps: ti.f32, c1: ti.f32, c2: ti.f32, l2: ti.f32,
               count: ti.template()):
    """The first `count` matrices in one loop over all their entries (one task on a GPU)."""
    total = p0.shape[0] * p0.shape[1]
    if ti.static(count > 1):
        total += p1.shape[0] * p1.shape[1]
    if ti.static(count > 2):
        total += p2.shape[0] * p2.shape[1]
    if ti.static(count > 3):
        total += p3.shape[0] * p3.shape[1]
    if ti.static(count > 4):
        total += p4.shape[0] * p4.shape[1]
    for e in range(total):
        first = _adam_entry(p0, g0, m0, v0, e, 0, lr, beta1, beta2, eps, c1, c2, l2)
        if ti.static(count > 1):
            first = _adam_entry(p1, g1, m1, v1, e, first, lr, beta1, beta2, eps, c1, c2, l2)
        if ti.static(count > 2):
            first = _adam_entry(p2, g2, m2, v2, e, first, lr, beta1, beta2, eps, c1, c2, l2)
        if ti.static(count > 3):
            first = _adam_entry(p3, g3, m3, v3, e, first, lr, beta1, beta2, eps, c1, c2, l2)
        if ti.static(count > 4):
            first = _adam_entry(p4, g4, m4, v4, e, first, lr, beta1, beta2, eps, c1, c2, l2)


@ti.func
def _adam_entry(p: ti.template(), g: ti.template(), m: ti.template(), v: ti.template(), e, first, lr, beta1,
                beta2, eps, c1, c2, l2):
    """Adam on entry e of all the matrices where it falls in this one (its entries numbered from
    `first`), zeroing its gradient; returns the first entry of the next matrix."""
    size = p.shape[0] * p.shape[1]
    if first <= e < first + size:
        i, j = (e - first) // p.shape[1], (e - first) % p.shape[1]
        p[i, j], m[i, j], v[i, j] = _update(p[i, j], g[i, j], m[i, j], v[i, j], lr, beta1, beta2, eps, c1, c2, l2)
        g[i, j] = 0.0
    return first + size
