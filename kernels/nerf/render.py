"""Volume rendering along rays, forward and backward (the NeRF quadrature).

Samples of ray r are the contiguous range [ray_start[r], ray_start[r] + ray_count[r]) of the
packed per-sample arrays: sigma (s,), rgb (s, 3), delta (s,), t (s,). With
alpha_i = 1 - exp(-sigma_i delta_i), T_i = prod_{k<i} (1 - alpha_k) and w_i = T_i alpha_i:
    C = sum_i w_i c_i + T_end bg,   D = sum_i w_i t_i (expected depth),   A = sum_i w_i.
Marching stops once T < t_stop; samples past that point get no weight and no gradient, in both
passes alike. The backward walks each ray front to back again and needs no per-sample T:
    dC/dc_i = w_i,   dC/dsigma_i = delta_i (T_{i+1} c_i - (C - C_{<=i})).
"""

import taichi as ti


@ti.kernel
def composite_forward(sigma: ti.types.ndarray(), rgb: ti.types.ndarray(), delta: ti.types.ndarray(),
                      t: ti.types.ndarray(), ray_start: ti.types.ndarray(), ray_count: ti.types.ndarray(),
                      bg: ti.types.ndarray(), out_rgb: ti.types.ndarray(), out_depth: ti.types.ndarray(),
                      out_opacity: ti.types.ndarray(), n_rays: ti.i32, t_stop: ti.f32):
    for r in range(n_rays):
        trans = 1.0
        c = ti.math.vec3(0.0)
        depth = 0.0
        start = ray_start[r]
        for s in range(start, start + ray_count[r]):
            if trans < t_stop:
                break
            alpha = 1.0 - ti.exp(-sigma[s] * delta[s])
            w = trans * alpha
            c += w * ti.math.vec3(rgb[s, 0], rgb[s, 1], rgb[s, 2])
            depth += w * t[s]
            trans *= 1.0 - alpha
        for ch in ti.static(range(3)):
            out_rgb[r, ch] = c[ch] + trans * bg[r, ch]
        out_depth[r] = depth
        out_opacity[r] = 1.0 - trans


@ti.kernel
def composite_backward(sigma: ti.types.ndarray(), rgb: ti.types.ndarray(), delta: ti.types.ndarray(),
                       ray_start: ti.types.ndarray(), ray_count: ti.types.ndarray(), bg: ti.types.ndarray(),
                       out_rgb: ti.types.ndarray(), grad_out_rgb: ti.types.ndarray(), grad_sigma: ti.types.ndarray(),
                       grad_rgb: ti.types.ndarray(), grad_bg: ti.types.ndarray(), n_rays: ti.i32, t_stop: ti.f32):
    """d loss / d (sigma, rgb, bg) from d loss / d out_rgb (written, not accumulated)."""
    for r in range(n_rays):
        g = ti.math.vec3(grad_out_rgb[r, 0], grad_out_rgb[r, 1], grad_out_rgb[r, 2])
        final = ti.math.vec3(out_rgb[r, 0], out_rgb[r, 1], out_rgb[r, 2])
        trans = 1.0
        acc = ti.math.vec3(0.0)
        start = ray_start[r]
        for s in range(start, start + ray_count[r]):
            if trans < t_stop:
                grad_sigma[s] = 0.0
                for ch in ti.static(range(3)):
                    grad_rgb[s, ch] = 0.0
                continue
            alpha = 1.0 - ti.exp(-sigma[s] * delta[s])
            w = trans * alpha
            col = ti.math.vec3(rgb[s, 0], rgb[s, 1], rgb[s, 2])
            acc += w * col
            after = trans * (1.0 - alpha)
            for ch in ti.static(range(3)):
                grad_rgb[s, ch] = w * g[ch]
            grad_sigma[s] = delta[s] * g.dot(after * col - (final - acc))
            trans = after
        for ch in ti.static(range(3)):
            grad_bg[r, ch] = trans * g[ch]


@ti.kernel
def mse_loss(pred: ti.types.ndarray(), target: ti.types.ndarray(), grad: ti.types.ndarray(), n_rays: ti.i32) -> ti.f64:
    """Mean squared error over rays and channels; writes its gradient w.r.t. pred."""
    total = ti.f64(0.0)
    scale = 1.0 / (3.0 * n_rays)
    for r, ch in ti.ndrange(n_rays, 3):
        d = pred[r, ch] - target[r, ch]
        grad[r, ch] = 2.0 * d * scale
        total += ti.f64(d * d * scale)
    return total
