"""A learned environment: linear RGB on an equirectangular texture (h, w, 3), looked up
bilinearly by ray direction for rays that leave the scene box; forward and backward.
u = atan2(y, x) / (2 pi) + 0.5 wraps around; v = acos(z) / pi is clamped at the poles."""

import math

import taichi as ti

from kernels.launch import kernel
from kernels.nerf.device import on_cpu
from kernels.nerf.march import box_span


@ti.func
def texel_coords(dx: ti.f32, dy: ti.f32, dz: ti.f32, h: ti.i32, w: ti.i32):
    """(left column, right column (wrapped), top row, weight of the right, weight of the bottom)."""
    u = (ti.atan2(dy, dx) / (2.0 * math.pi) + 0.5) * w - 0.5
    v = ti.acos(ti.math.clamp(dz, -1.0, 1.0)) / math.pi * h - 0.5
    v = ti.math.clamp(v, 0.0, h - 1.0)
    u0 = ti.floor(u)
    v0 = ti.min(ti.floor(v), h - 2.0)
    a = (ti.i32(u0) % w + w) % w
    return a, (a + 1) % w, ti.i32(v0), u - u0, v - v0


@kernel
def env_forward(dirs: ti.types.ndarray(), tex: ti.types.ndarray(), out: ti.types.ndarray(), n: ti.i32):
    h, w = tex.shape[0], tex.shape[1]
    for r in range(n):
        a, b, i0, fu, fv = texel_coords(dirs[r, 0], dirs[r, 1], dirs[r, 2], h, w)
        for ch in ti.static(range(3)):
            top = (1.0 - fu) * tex[i0, a, ch] + fu * tex[i0, b, ch]
            bot = (1.0 - fu) * tex[i0 + 1, a, ch] + fu * tex[i0 + 1, b, ch]
            out[r, ch] = (1.0 - fv) * top + fv * bot


def env_backward(dirs, grad_out, grad_tex, n: int) -> None:
    """grad_tex += d loss / d tex. Many rays add to one texel: atomically on a GPU; on a CPU
    the rays go in order, so the sums (and a seeded training) come out the same every run."""
    _env_backward(dirs, grad_out, grad_tex, n, on_cpu())


@kernel
def _env_backward(dirs: ti.types.ndarray(), grad_out: ti.types.ndarray(), grad_tex: ti.types.ndarray(), n: ti.i32,
                  serial: ti.template()):
    h, w = grad_tex.shape[0], grad_tex.shape[1]
    ti.loop_config(serialize=serial)
    for r in range(n):
        a, b, i0, fu, fv = texel_coords(dirs[r, 0], dirs[r, 1], dirs[r, 2], h, w)
        for ch in ti.static(range(3)):
            g = grad_out[r, ch]
            grad_tex[i0, a, ch] += (1.0 - fu) * (1.0 - fv) * g
            grad_tex[i0, b, ch] += fu * (1.0 - fv) * g
            grad_tex[i0 + 1, a, ch] += (1.0 - fu) * fv * g
            grad_tex[i0 + 1, b, ch] += fu * fv * g


@kernel
def zero_floor_rays(origins: ti.types.ndarray(), dirs: ti.types.ndarray(), box_min: ti.math.vec3,
                    box_max: ti.math.vec3, values: ti.types.ndarray(), n: ti.i32):
    """values[r, :] = 0 for each ray r that leaves the scene box through its floor (z = box_min.z,
    going down): such a ray has crossed the table, which no light comes through, so it sees
    black instead of the environment map (applied to the background colours after env_forward,
    and to their gradients before env_backward). A ray that misses the box keeps its value."""
    for r in range(n):
        o = ti.math.vec3(origins[r, 0], origins[r, 1], origins[r, 2])
        d = ti.math.vec3(dirs[r, 0], dirs[r, 1], dirs[r, 2])
        span = box_span(o, d, box_min, box_max)
        if d[2] < -1e-12 and span[0] <= span[1]:
            t_floor = (box_min[2] - o[2]) / d[2]
            if t_floor <= span[1] * (1.0 + 1e-5) + 1e-7:
                for c in range(values.shape[1]):
                    values[r, c] = 0.0
