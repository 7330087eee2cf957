"""The capped distortion loss of kernels/nerf/capped_distortion.py for a GPU: the same loss and
gradient, with each ray's work spread over many threads instead of one.

One thread a ray left a GPU with a few thousand threads, the one with the longest ray walking
its samples and, for each, its neighbours within the cap (a 400-sample ray at a 1.5 mm step
and a 3 cm cap: some 16000 dependent loads), which took more than half of a training step.
Here, after render.composite_train_pieces (whose `pieces` hold each piece's transmittance
before it and where each ray stops):
1. each piece's weights w_s = T_s alpha_s (zero past the stopping point) and their sum;
2. each ray's total weight W;
3. each sample's g_s, its ray cut into FINE pieces of a sample or two, one thread each;
4. each piece's sum of w_s g_s, then per ray their prefix and total;
5. each piece's gradient, front to back from its transmittance and the w g before it.
`sums` (rays, PIECES + 1, 2) holds a piece's [sum w, w g before it], and the ray's [W, sum w g].
The ray's loss is half its sum of w g (the loss is quadratic in the weights, so sum_k w_k dL/dw_k
= 2 L): `loss` adds them up on the host when asked. The kernel returns nothing, so that a step
need not wait for the card here (one thread a ray also added each ray's loss into one float64,
which ten thousand rays queue for).
The floats differ from the one-thread-a-ray kernel's in the last bits (the products and sums
are taken in another order).
"""

import numpy as np
import taichi as ti

from kernels.launch import kernel
from kernels.nerf.capped_distortion import add_sigma_gradient, capped_pairs
from kernels.nerf.render import PIECES, piece_range, split_range

FINE = 64
"""Pieces a ray is cut into for the pairs' sums (step 3)."""


@ti.func
def _stop(pieces: ti.template(), r, start):
    """The first sample of ray r past its stopping point, as composite_train_pieces found it."""
    return start + ti.cast(pieces[r, PIECES, 3], ti.i32)


@kernel
def capped_distortion_backward_pieces(sigma: ti.types.ndarray(), delta: ti.types.ndarray(), t: ti.types.ndarray(),
                                      ray_start: ti.types.ndarray(), ray_count: ti.types.ndarray(),
                                      pieces: ti.types.ndarray(), grad_sigma: ti.types.ndarray(),
                                      w: ti.types.ndarray(), g: ti.types.ndarray(), sums: ti.types.ndarray(),
                                      n_rays: ti.i32, weight: ti.f32, cap: ti.f32):
    """The loss's gradient added into grad_sigma; the loss in `sums` (see `loss`). `pieces` as
    composite_train_pieces left them; w and g: a value a sample, scratch."""
    scale = weight / ti.max(n_rays, 1)
    for r, p in ti.ndrange(n_rays, PIECES):
        start = ray_start[r]
        a, b = piece_range(start, ray_count[r], p)
        stop = _stop(pieces, r, start)
        trans = pieces[r, p, 0]
        w_sum = 0.0
        for s in range(a, b):
            ws = 0.0
            if s < stop:
                alpha = 1.0 - ti.exp(-sigma[s] * delta[s])
                ws = trans * alpha
                trans *= 1.0 - alpha
            w[s] = ws
            w_sum += ws
        sums[r, p, 0] = w_sum
    for r in range(n_rays):
        w_all = 0.0
        for p in range(PIECES):
            w_all += sums[r, p, 0]
        sums[r, PIECES, 0] = w_all
    for r, q in ti.ndrange(n_rays, FINE):
        start = ray_start[r]
        end = _stop(pieces, r, start)
        a, b = split_range(start, ray_count[r], q, FINE)
        w_all = sums[r, PIECES, 0]
        for k in range(a, ti.min(b, end)):
            g[k] = 2.0 * capped_pairs(k, start, end, w, t, w_all, cap) + 2.0 / 3.0 * w[k] * delta[k]
    for r, p in ti.ndrange(n_rays, PIECES):
        start = ray_start[r]
        a, b = piece_range(start, ray_count[r], p)
        end = ti.min(b, _stop(pieces, r, start))
        wg = 0.0
        for s in range(a, end):
            wg += w[s] * g[s]
        sums[r, p, 1] = wg
    for r in range(n_rays):
        before = 0.0
        for p in range(PIECES):
            piece = sums[r, p, 1]
            sums[r, p, 1] = before
            before += piece
        sums[r, PIECES, 1] = before
    for r, p in ti.ndrange(n_rays, PIECES):
        start = ray_start[r]
        a, b = piece_range(start, ray_count[r], p)
        end = ti.min(b, _stop(pieces, r, start))
        add_sigma_gradient(a, end, pieces[r, p, 0], sums[r, p, 1], sums[r, PIECES, 1], sigma, delta, w, g, grad_sigma,
                           scale)


def loss(sums, n_rays: int, weight: float) -> float:
    """The loss of the last capped_distortion_backward_pieces on these sums (waits for the card)."""
    ray_wg = sums.to_numpy()[:n_rays, PIECES, 1].astype(np.float64)
    return float(weight / max(n_rays, 1) * 0.5 * ray_wg.sum())
