"""Volume rendering along rays, forward and backward (the NeRF quadrature).

Samples of ray r are the contiguous range [ray_start[r], ray_start[r] + ray_count[r]) of the
packed per-sample arrays: sigma (s,), rgb (s, 3), delta (s,), t (s,). With
alpha_i = 1 - exp(-sigma_i delta_i), T_i = prod_{k<i} (1 - alpha_k) and w_i = T_i alpha_i:
    C = sum_i w_i c_i + T_end bg,   D = sum_i w_i t_i (expected depth),   A = sum_i w_i.
Marching stops once T < t_stop; samples past that point get no weight and no gradient, in both
passes alike. The backward walks each ray front to back again and needs no per-sample T
(final = C, the whole colour with the background, as the backward's sum ends there):
    dC/dc_i = w_i,   dC/dsigma_i = delta_i (T_{i+1} c_i - (C - C_{<=i})).
"""

import taichi as ti

from kernels.launch import kernel


@kernel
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


@kernel
def composite_train(sigma: ti.types.ndarray(), rgb: ti.types.ndarray(), delta: ti.types.ndarray(),
                    ray_start: ti.types.ndarray(), ray_count: ti.types.ndarray(), bg: ti.types.ndarray(),
                    target: ti.types.ndarray(), grad_sigma: ti.types.ndarray(), grad_rgb: ti.types.ndarray(),
                    grad_bg: ti.types.ndarray(), ray_loss: ti.types.ndarray(), n_rays: ti.i32, t_stop: ti.f32):
    """The training step's rendering in one pass over each ray, its samples read twice and
    nothing per ray left in memory between: the forward quadrature (C), the loss, the mean over
    rays and channels of (C - target)^2, whose share ray r writes to ray_loss[r], and the
    gradients of that loss with respect to sigma, rgb and bg (written, not accumulated)."""
    scale = 1.0 / (3.0 * n_rays)
    for r in range(n_rays):
        start = ray_start[r]
        end = start + ray_count[r]
        trans = 1.0
        final = ti.math.vec3(0.0)
        for s in range(start, end):
            if trans < t_stop:
                break
            trans, final = accumulate(s, trans, final, sigma, rgb, delta)
        final, g = pixel_loss(r, final, trans, bg, target, scale, ray_loss, grad_bg)
        trans = 1.0
        acc = ti.math.vec3(0.0)
        for s in range(start, end):
            if trans < t_stop:
                zero_gradients(s, grad_sigma, grad_rgb)
                continue
            trans, acc = sample_gradients(s, trans, acc, final, g, sigma, rgb, delta, grad_sigma, grad_rgb)


@ti.func
def accumulate(s, trans, c, sigma: ti.template(), rgb: ti.template(), delta: ti.template()):
    """Sample s composited under the transmittance `trans` onto the colour `c` gathered before
    it; returns the transmittance and colour after it."""
    alpha = 1.0 - ti.exp(-sigma[s] * delta[s])
    c += trans * alpha * ti.math.vec3(rgb[s, 0], rgb[s, 1], rgb[s, 2])
    return trans * (1.0 - alpha), c


@ti.func
def pixel_loss(r, c, trans, bg: ti.template(), target: ti.template(), scale, ray_loss: ti.template(),
               grad_bg: ti.template()):
    """Ray r's pixel (its samples' colour c, the background behind what transmittance is left),
    its share of the loss into ray_loss[r] and the background's gradient into grad_bg[r];
    returns the pixel and the loss's gradient with respect to it."""
    final = c + trans * ti.math.vec3(bg[r, 0], bg[r, 1], bg[r, 2])
    diff = final - ti.math.vec3(target[r, 0], target[r, 1], target[r, 2])
    ray_loss[r] = diff.dot(diff) * scale
    g = 2.0 * scale * diff
    for ch in ti.static(range(3)):
        grad_bg[r, ch] = trans * g[ch]
    return final, g


@ti.func
def zero_gradients(s, grad_sigma: ti.template(), grad_rgb: ti.template()):
    """Sample s lies past its ray's stopping point: no gradient."""
    grad_sigma[s] = 0.0
    for ch in ti.static(range(3)):
        grad_rgb[s, ch] = 0.0


@ti.func
def sample_gradients(s, trans, acc, final, g, sigma: ti.template(), rgb: ti.template(), delta: ti.template(),
                     grad_sigma: ti.template(), grad_rgb: ti.template()):
    """Sample s's gradients (the module's formulas) given the transmittance before it and the
    colour `acc` gathered before it, the pixel `final` and the loss's gradient g with respect to
    it; returns the transmittance and gathered colour after it."""
    alpha = 1.0 - ti.exp(-sigma[s] * delta[s])
    w = trans * alpha
    col = ti.math.vec3(rgb[s, 0], rgb[s, 1], rgb[s, 2])
    acc += w * col
    after = trans * (1.0 - alpha)
    for ch in ti.static(range(3)):
        grad_rgb[s, ch] = w * g[ch]
    grad_sigma[s] = delta[s] * g.dot(after * col - (final - acc))
    return after, acc


PIECES = 8
"""Pieces each ray's samples are cut into by composite_train_pieces: one thread a piece."""


@ti.func
def piece_range(start, count, p):
    """Samples [a, b) of piece p of a ray's count samples from start: equal pieces."""
    return split_range(start, count, p, PIECES)


@ti.func
def split_range(start, count, p, parts: ti.template()):
    """Samples [a, b) of part p of `parts` equal parts of a ray's count samples from start."""
    length = (count + parts - 1) // parts
    a = start + ti.min(p * length, count)
    return a, start + ti.min((p + 1) * length, count)


@kernel
def composite_train_pieces(sigma: ti.types.ndarray(), rgb: ti.types.ndarray(), delta: ti.types.ndarray(),
                           ray_start: ti.types.ndarray(), ray_count: ti.types.ndarray(), bg: ti.types.ndarray(),
                           target: ti.types.ndarray(), grad_sigma: ti.types.ndarray(),
                           grad_rgb: ti.types.ndarray(), grad_bg: ti.types.ndarray(), ray_loss: ti.types.ndarray(),
                           pieces: ti.types.ndarray(), n_rays: ti.i32, t_stop: ti.f32):
    """composite_train's sums and gradients with each ray cut into PIECES pieces, one thread a
    piece (one thread a ray left a GPU with a few thousand threads, each waiting on its ray's
    loads one sample after another). pieces (n_rays, PIECES + 2, 4) is scratch:
    1. each piece's transmittance and colour as if its ray began there;
    2. each ray in turn: its pieces' transmittance and colour before them (the piece where the
       transmittance falls below t_stop marched again sample by sample, to find where the ray
       stops), the pixel, the loss and its gradient g;
    3. each piece's gradients, from the transmittance and colour before it.
    The same stopping rule as composite_train: a sample gets weight while T >= t_stop."""
    scale = 1.0 / (3.0 * n_rays)
    for r, p in ti.ndrange(n_rays, PIECES):
        a, b = piece_range(ray_start[r], ray_count[r], p)
        trans = 1.0
        c = ti.math.vec3(0.0)
        for s in range(a, b):
            trans, c = accumulate(s, trans, c, sigma, rgb, delta)
        pieces[r, p, 0] = trans
        for ch in ti.static(range(3)):
            pieces[r, p, ch + 1] = c[ch]
    for r in range(n_rays):
        start, count = ray_start[r], ray_count[r]
        trans = 1.0
        c = ti.math.vec3(0.0)
        stop = count  # the first sample (counted from start) past the stopping point
        for p in range(PIECES):
            a, b = piece_range(start, count, p)
            t_piece = pieces[r, p, 0]
            c_piece = ti.math.vec3(pieces[r, p, 1], pieces[r, p, 2], pieces[r, p, 3])
            pieces[r, p, 0] = trans
            for ch in ti.static(range(3)):
                pieces[r, p, ch + 1] = c[ch]
            if stop == count and a < b:
                if trans * t_piece >= t_stop:
                    c += trans * c_piece
                    trans *= t_piece
                else:  # the ray stops in this piece, or the next piece finds it stopped at once
                    for s in range(a, b):
                        if trans < t_stop:
                            stop = s - start
                            break
                        trans, c = accumulate(s, trans, c, sigma, rgb, delta)
        final, g = pixel_loss(r, c, trans, bg, target, scale, ray_loss, grad_bg)
        for ch in ti.static(range(3)):
            pieces[r, PIECES, ch] = final[ch]
            pieces[r, PIECES + 1, ch] = g[ch]
        pieces[r, PIECES, 3] = ti.cast(stop, ti.f32)
    for r, p in ti.ndrange(n_rays, PIECES):
        start = ray_start[r]
        a, b = piece_range(start, ray_count[r], p)
        stop = start + ti.cast(pieces[r, PIECES, 3], ti.i32)
        final = ti.math.vec3(pieces[r, PIECES, 0], pieces[r, PIECES, 1], pieces[r, PIECES, 2])
        g = ti.math.vec3(pieces[r, PIECES + 1, 0], pieces[r, PIECES + 1, 1], pieces[r, PIECES + 1, 2])
        trans = pieces[r, p, 0]
        acc = ti.math.vec3(pieces[r, p, 1], pieces[r, p, 2], pieces[r, p, 3])
        for s in range(a, b):
            if s >= stop:
                zero_gradients(s, grad_sigma, grad_rgb)
                continue
            trans, acc = sample_gradients(s, trans, acc, final, g, sigma, rgb, delta, grad_sigma, grad_rgb)


@kernel
def distortion_backward(sigma: ti.types.ndarray(), delta: ti.types.ndarray(), t: ti.types.ndarray(),
                        ray_start: ti.types.ndarray(), ray_count: ti.types.ndarray(), grad_sigma: ti.types.ndarray(),
                        n_rays: ti.i32, t_stop: ti.f32, weight: ti.f32) -> ti.f64:
    """Mip-NeRF 360's distortion loss, weight x its mean over rays, returned; its gradient is
    added into grad_sigma (after composite_train wrote the colour's). Per ray, with the
    weights w_i of the quadrature above and sample i standing for [t_i - delta_i/2, t_i + delta_i/2]:
        L = sum_ij w_i w_j |t_i - t_j| + 1/3 sum_i w_i^2 delta_i.
    It is small where a ray's weight sits in one thin surface and large where it is spread out
    (a haze in front of the table, a floater): the field is pushed to put it in one place.
    With W, S the sums of w and w t before (<) and after (>) sample k,
        dL/dw_k = g_k = 2 (t_k (W_< - W_>) - S_< + S_>) + 2/3 w_k delta_k,
    and through w_k = T_k alpha_k, as for a colour channel with value g:
        dL/dsigma_i = delta_i (T_{i+1} g_i - sum_{k>i} w_k g_k)."""
    total = ti.f64(0.0)
    scale = weight / ti.max(n_rays, 1)
    for r in range(n_rays):
        start = ray_start[r]
        end = start + ray_count[r]
        # Pass 1: the sums of w and w t over the ray.
        trans = 1.0
        w_all = 0.0
        wt_all = 0.0
        for s in range(start, end):
            if trans < t_stop:
                break
            alpha = 1.0 - ti.exp(-sigma[s] * delta[s])
            w = trans * alpha
            w_all += w
            wt_all += w * t[s]
            trans *= 1.0 - alpha
        # Pass 2: the loss and sum_k w_k g_k.
        trans = 1.0
        w_before = 0.0
        wt_before = 0.0
        loss = 0.0
        wg_all = 0.0
        for s in range(start, end):
            if trans < t_stop:
                break
            alpha = 1.0 - ti.exp(-sigma[s] * delta[s])
            w = trans * alpha
            inner = t[s] * (2.0 * w_before + w - w_all) + (wt_all - wt_before - w * t[s]) - wt_before
            loss += w * inner + w * w * delta[s] / 3.0
            wg_all += w * (2.0 * inner + 2.0 / 3.0 * w * delta[s])
            w_before += w
            wt_before += w * t[s]
            trans *= 1.0 - alpha
        total += ti.f64(scale * loss)
        # Pass 3: the gradient, front to back.
        trans = 1.0
        w_before = 0.0
        wt_before = 0.0
        wg_before = 0.0
        for s in range(start, end):
            if trans < t_stop:
                break
            alpha = 1.0 - ti.exp(-sigma[s] * delta[s])
            w = trans * alpha
            inner = t[s] * (2.0 * w_before + w - w_all) + (wt_all - wt_before - w * t[s]) - wt_before
            g = 2.0 * inner + 2.0 / 3.0 * w * delta[s]
            after = trans * (1.0 - alpha)
            wg_before += w * g
            grad_sigma[s] += scale * delta[s] * (after * g - (wg_all - wg_before))
            w_before += w
            wt_before += w * t[s]
            trans = after
    return total
