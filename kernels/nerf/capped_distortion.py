"""Mip-NeRF 360's distortion loss with each pair's distance capped: weight x the mean over rays of
    L = sum_{i != j} w_i w_j min(|t_i - t_j|, cap) + 1/3 sum_i w_i^2 delta_i,
with the weights w_i of the renderer's quadrature (kernels/nerf/render.py) over each ray's
samples up to its stopping point (T < t_stop).

The full loss (render.distortion_backward) charges every pair of a ray's weights for their
distance, so a clear wall pays for the distance to the table it shows: a 15 cm vessel three
times what a 5 cm one pays, and at a weight that clears a small object's haze the tall glass is
pushed out of the field. Capped, a haze a centimetre or two round a surface still gathers into
it, and every glass pays for the table behind it as one `cap` in front of it would.

With W_k the sum of the weights within `cap` of sample k (k excluded) and W the ray's,
    g_k = dL/dw_k = 2 (sum_{|t_k - t_j| < cap} w_j |t_k - t_j| + cap (W - W_k - w_k))
          + 2/3 w_k delta_k,
and through w_k = T_k alpha_k as for a colour channel with value g:
    dL/dsigma_i = delta_i (T_{i+1} g_i - sum_{k>i} w_k g_k).
Each ray's w and g go through `w` and `g`, buffers of one value a sample.
"""

import taichi as ti

from kernels.launch import kernel


@ti.func
def capped_pairs(k, start, end, w: ti.template(), t: ti.template(), w_all, cap):
    """sum_j w_j min(|t_k - t_j|, cap) over the ray's other weighted samples [start, end), the
    neighbours within the cap one by one and the rest (total weight w_all) at the cap."""
    pairs = 0.0
    w_near = 0.0
    j = k - 1
    while j >= start and t[k] - t[j] < cap:
        pairs += w[j] * (t[k] - t[j])
        w_near += w[j]
        j -= 1
    j = k + 1
    while j < end and t[j] - t[k] < cap:
        pairs += w[j] * (t[j] - t[k])
        w_near += w[j]
        j += 1
    return pairs + cap * ti.max(w_all - w_near - w[k], 0.0)


@ti.func
def add_sigma_gradient(a, b, trans, wg_before, wg_all, sigma: ti.template(), delta: ti.template(), w: ti.template(),
                       g: ti.template(), grad_sigma: ti.template(), scale):
    """dL/dsigma_s = delta_s (T_{s+1} g_s - sum_{k>s} w_k g_k), scaled, added for the samples
    [a, b) of a ray: `trans` the transmittance before a, `wg_before` the sum of w g before it,
    `wg_all` the ray's."""
    for s in range(a, b):
        alpha = 1.0 - ti.exp(-sigma[s] * delta[s])
        after = trans * (1.0 - alpha)
        wg_before += w[s] * g[s]
        grad_sigma[s] += scale * delta[s] * (after * g[s] - (wg_all - wg_before))
        trans = after


@kernel
def capped_distortion_backward(sigma: ti.types.ndarray(), delta: ti.types.ndarray(), t: ti.types.ndarray(),
                               ray_start: ti.types.ndarray(), ray_count: ti.types.ndarray(),
                               grad_sigma: ti.types.ndarray(), w: ti.types.ndarray(), g: ti.types.ndarray(),
                               n_rays: ti.i32, t_stop: ti.f32, weight: ti.f32, cap: ti.f32) -> ti.f64:
    """The loss returned; its gradient added into grad_sigma."""
    total = ti.f64(0.0)
    scale = weight / ti.max(n_rays, 1)
    for r in range(n_rays):
        start = ray_start[r]
        end = start
        # Pass 1: the weights, up to the stopping point, and their sum.
        trans = 1.0
        w_all = 0.0
        for s in range(start, start + ray_count[r]):
            if trans < t_stop:
                break
            alpha = 1.0 - ti.exp(-sigma[s] * delta[s])
            w[s] = trans * alpha
            w_all += w[s]
            trans *= 1.0 - alpha
            end = s + 1
        # Pass 2: each weight's g (the pairs within the cap one by one), the loss, and sum_k w_k g_k.
        loss = 0.0
        wg_all = 0.0
        for k in range(start, end):
            pairs = capped_pairs(k, start, end, w, t, w_all, cap)
            own = w[k] * w[k] * delta[k]
            loss += w[k] * pairs + own / 3.0
            g[k] = 2.0 * pairs + 2.0 / 3.0 * w[k] * delta[k]
            wg_all += w[k] * g[k]
        total += ti.f64(scale * loss)
        # Pass 3: the gradient, front to back.
        add_sigma_gradient(start, end, 1.0, 0.0, wg_all, sigma, delta, w, g, grad_sigma, scale)
    return total
