"""Depth by ray marching the trained density: NeRF's expected depth, the median depth, and
Dex-NeRF's transparency-aware threshold depth, in one fused pass per pixel.

Depth needs only the density, so each task evaluates the hash encoding and the density network
in registers (raw = w2[0] . relu(w1 . enc), sigma = exp(raw)), with no sample buffers, and stops
once the ray is opaque and the threshold has been found. One task per pixel of a pinhole camera
(OpenGL axes, pixel centres at +0.5), marching the scene box at a fixed step from half a step in,
skipping cells the depth occupancy grid marks empty. With alpha_i = 1 - exp(-sigma_i step),
T_i = prod_{k<i} (1 - alpha_k), w_i = T_i alpha_i and t_i the sample's distance along the unit ray:

  vanilla    sum_i w_i t_i / sum_i w_i where sum_i w_i >= min_opacity. (The paper's
             D = sum_i w_i delta_i is a typo for the sample distance t_i.) Divided by the opacity:
             the expected depth given that the ray ends in the box, not pulled toward the camera
             where it is partly transparent.
  median     where the accumulated weight crosses 0.5 (linear within the sample's interval).
  threshold  the first point where raw sigma > m: the first sample above m brackets it with the
             sample before, which was below (or in an empty cell, or outside the box); `refine`
             bisections of that bracket and a final linear step in log sigma place the crossing
             independently of the step size.

Every result is the z-depth along the optical axis, NaN where the method found nothing. With
`vanilla` off only the threshold depth is made (vanilla, median and opacity are NaN), and a ray
stops at its first crossing instead of marching on until it is opaque. Steps lie at
t0 + i step, every one looked up in the occupancy grid: jumping over empty cells to the same
steps (march.next_step, as training marches) made this kernel 30-45 % slower on an H200
(benchmarks/history/gpu_speed.md: the H200's depth timings with and without the jumps), its
steps being few and its density evaluations most of the work.
Shapes: table (L, T, F), resolution (L, 3), w1 (H, L*F), w2 (>=1, H), occupancy (gx, gy, gz) uint8
over the box; out (4, h*w): vanilla, median, threshold, opacity.
"""

import taichi as ti

from kernels.launch import kernel
from kernels.nerf.hashgrid import corner_offset, corner_weight, level_resolution, vertex_index
from kernels.nerf.march import box_span, occupied


@ti.func
def density_raw(u: ti.math.vec3, table: ti.template(), resolution: ti.template(), w1: ti.template(),
                w2: ti.template(), features: ti.template(), hidden: ti.template()) -> ti.f32:
    """log sigma at box-normalised position u in [0, 1]^3 (the density network's first output)."""
    levels, size = table.shape[0], table.shape[1]
    h = ti.Vector.zero(ti.f32, hidden)
    for l in range(levels):
        res = level_resolution(resolution, l)
        q = u * ti.cast(res, ti.f32)
        base = ti.min(ti.max(ti.floor(q, ti.i32), 0), res - 1)
        frac = q - base
        feat = ti.Vector.zero(ti.f32, features)
        for corner in ti.static(range(8)):
            w = corner_weight(frac, corner)
            idx = vertex_index(base + corner_offset(corner), res, size)
            for f in ti.static(range(features)):
                feat[f] += w * table[l, idx, f]
        for j in ti.static(range(hidden)):
            for f in ti.static(range(features)):
                h[j] += w1[j, l * features + f] * feat[f]
    raw = 0.0
    for j in ti.static(range(hidden)):
        raw += w2[0, j] * ti.max(h[j], 0.0)
    return raw


@ti.func
def raw_at(o, d, t, box_min, box_max, table: ti.template(), resolution: ti.template(), w1: ti.template(),
           w2: ti.template(), features: ti.template(), hidden: ti.template()) -> ti.f32:
    u = ti.math.clamp((o + t * d - box_min) / (box_max - box_min), 0.0, 1.0)
    return density_raw(u, table, resolution, w1, w2, features, hidden)


@kernel
def render_depth(c2w: ti.types.ndarray(), fx: ti.f32, fy: ti.f32, cx: ti.f32, cy: ti.f32, width: ti.i32,
                 height: ti.i32, box_min: ti.math.vec3, box_max: ti.math.vec3, occupancy: ti.types.ndarray(),
                 table: ti.types.ndarray(), resolution: ti.types.ndarray(), w1: ti.types.ndarray(),
                 w2: ti.types.ndarray(), step: ti.f32, log_threshold: ti.f32, refine: ti.i32, min_opacity: ti.f32,
                 t_stop: ti.f32, out: ti.types.ndarray(), features: ti.template(), hidden: ti.template(),
                 vanilla: ti.template()):
    nan = ti.math.nan
    for r in range(width * height):
        row, col = r // width, r % width
        cam = ti.math.vec3((col + 0.5 - cx) / fx, -(row + 0.5 - cy) / fy, -1.0)
        dw = ti.math.vec3(0.0)
        o = ti.math.vec3(0.0)
        for k in ti.static(range(3)):
            dw[k] = c2w[k, 0] * cam[0] + c2w[k, 1] * cam[1] + c2w[k, 2] * cam[2]
            o[k] = c2w[k, 3]
        norm = dw.norm()
        d = dw / norm  # a distance t along d is the z-depth t / norm
        span = box_span(o, d, box_min, box_max)
        trans, acc, acc_t = 1.0, 0.0, 0.0
        median, first = -1.0, -1.0
        t0 = span[0] + 0.5 * step
        i = 0
        # One density evaluation per pass, at the march's next step or at the bisection's next
        # point (`bisect` counts the bisections left; -1: marching): each inlined evaluation is
        # the whole encoding and network, and one site instead of three compiles in a third of
        # the time.
        bisect = -1
        lo, hi, raw_lo, raw_hi, t = 0.0, 0.0, 0.0, 0.0, 0.0
        while True:
            at = 0.0
            if bisect < 0:
                if t0 + i * step >= span[1]:
                    break
                t = t0 + i * step
                i += 1
                if occupied(occupancy, o + t * d, box_min, box_max) == 0:
                    continue
                at = t
            elif bisect > refine:  # the bracket's lower end, before the first bisection
                at = lo
            else:
                at = 0.5 * (lo + hi)
            raw = raw_at(o, d, at, box_min, box_max, table, resolution, w1, w2, features, hidden)
            if bisect < 0:
                if first < 0.0 and raw > log_threshold:
                    lo, hi, raw_hi = ti.max(t - step, span[0]), t, raw
                    bisect = refine + 1
                if ti.static(vanilla):
                    if trans >= t_stop:
                        alpha = 1.0 - ti.exp(-ti.exp(raw) * step)
                        w = trans * alpha
                        if median < 0.0 and acc + w >= 0.5:
                            median = t - 0.5 * step + step * (0.5 - acc) / w
                        acc += w
                        acc_t += w * t
                        trans *= 1.0 - alpha
                    elif first >= 0.0:
                        break
            elif bisect > refine:
                raw_lo = raw
                bisect = refine
            else:
                if raw > log_threshold:
                    hi, raw_hi = at, raw
                else:
                    lo, raw_lo = at, raw
                bisect -= 1
            if bisect == 0:  # the bracket is refined: place the crossing
                bisect = -1
                first = lo
                if raw_lo < log_threshold:  # below at lo, above at hi: a linear step in log sigma
                    first = lo + (hi - lo) * ti.min((log_threshold - raw_lo) / (raw_hi - raw_lo), 1.0)
                if ti.static(not vanilla):
                    break
                if trans < t_stop:  # opaque already: nothing more to accumulate
                    break
        if ti.static(vanilla):
            out[0, r] = acc_t / acc / norm if acc >= min_opacity and acc > 0.0 else nan
            out[1, r] = median / norm if median >= 0.0 else nan
            out[3, r] = acc
        out[2, r] = first / norm if first >= 0.0 else nan


@kernel
def lattice_density(table: ti.types.ndarray(), resolution: ti.types.ndarray(), w1: ti.types.ndarray(),
                    w2: ti.types.ndarray(), out: ti.types.ndarray(), features: ti.template(), hidden: ti.template()):
    """out[i, j, k] = log sigma at box-normalised (i, j, k) / (shape - 1): a lattice over the box,
    corners included, from which the host builds the depth occupancy grid."""
    nx, ny, nz = out.shape[0], out.shape[1], out.shape[2]
    for i, j, k in ti.ndrange(nx, ny, nz):
        u = ti.math.vec3(i / (nx - 1), j / (ny - 1), k / (nz - 1))
        out[i, j, k] = density_raw(u, table, resolution, w1, w2, features, hidden)
