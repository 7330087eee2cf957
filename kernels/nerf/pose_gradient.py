"""The loss's gradient with respect to a small rigid correction of each training camera (for
refining the poses the rays come from, as BARF and nerfstudio do).

A view's correction is a twist xi = (omega, v) in world axes that turns the camera about a pivot
`p` in front of it, on its optical axis, and then moves it: R' = exp(omega) R,
c' = p + exp(omega) (c - p) + v, with c - p = pivot z (z the camera's third axis in world, R's
third column, pointing back from the view). At pivot 0 the camera turns about its own centre;
with the pivot at the depth of the scene, a turn orbits the scene (the image of the pivot stays
put) and a move shifts the whole image, two motions an image tells apart well, where a turn
about the centre and a sideways move look alike on a shallow scene. A ray's direction and
origin, which lies `near` along it from the centre, move as d' = exp(omega) d and o' = c' + near
d', and its samples x_i = o + t_i d with them (the t_i held fixed). At xi = 0, with g_x the
gradient at the samples (world units) and g_d that at the direction the colour network sees,
    dL/d omega = sum over rays of d x (near G_o + G_d) + pivot z x G_o,   dL/dv = sum of G_o,
    G_o = sum_i g_x(i),   G_d = sum_i (t_i g_x(i) + g_d(i)).

One focal correction shared by every view scales the focal lengths, f' = f exp(rho). A pixel's
direction is d = normalize(R w), w = ((u - cx) / f', -(v - cy) / f', -1), so at rho = 0, with z
the camera's third axis in world (R's third column, pointing back from the view) and
G = near G_o + G_d the gradient at the direction,
    dd/drho = (d . z) (z - (d . z) d),   dL/drho = sum over rays of (d . z) (G . z - (d . z)(G . d)).
The same correction moves each camera back along its axis, c' = c + s (exp(rho) - 1) z with s
its `dolly` distance (a dolly zoom: the plane s in front keeps its size in the image, so that
what the focal length changes is the perspective, not the magnification a field would learn),
which adds s z . G_o a ray.
"""

import taichi as ti

from kernels.launch import kernel
from kernels.nerf.device import on_cpu


def twist_backward(dirs, ts, ray_start, ray_count, grad_unit, grad_dirs, inv_extent, near: float, ray_view, c2w, pivot,
                   dolly, grad_twist, grad_focal, n_rays: int) -> None:
    """grad_twist (views, 6) += each ray's share (omega, v), ray r belonging to view ray_view[r],
    and grad_focal[0] += its share of the shared focal correction's gradient (c2w (views, 4, 4)
    the poses the rays came from, pivot (views,) each view's pivot distance).
    grad_unit (n, 3) is the gradient at the samples in box-normalised coordinates
    (hashgrid.encode_input_backward), turned into world units by inv_extent (1 / the box's
    extent per axis); grad_dirs (n, 3) the gradient at the samples' view directions
    (sh.sh_input_backward); `near` the origins' distance from their camera's centre.
    Thousands of rays add into each view's six numbers: atomically on a GPU; on a CPU the rays
    go in order, so the sums (and a seeded training that refines poses) come out the same every
    run."""
    _twist_backward(dirs, ts, ray_start, ray_count, grad_unit, grad_dirs, inv_extent, near, ray_view, c2w, pivot,
                    dolly, grad_twist, grad_focal, n_rays, on_cpu())


@kernel
def _twist_backward(dirs: ti.types.ndarray(), ts: ti.types.ndarray(),
                    ray_start: ti.types.ndarray(), ray_count: ti.types.ndarray(), grad_unit: ti.types.ndarray(),
                    grad_dirs: ti.types.ndarray(), inv_extent: ti.math.vec3, near: ti.f32,
                    ray_view: ti.types.ndarray(), c2w: ti.types.ndarray(), pivot: ti.types.ndarray(),
                    dolly: ti.types.ndarray(), grad_twist: ti.types.ndarray(), grad_focal: ti.types.ndarray(),
                    n_rays: ti.i32, serial: ti.template()):
    ti.loop_config(serialize=serial)
    for r in range(n_rays):
        d = ti.math.vec3(dirs[r, 0], dirs[r, 1], dirs[r, 2])
        g_o = ti.math.vec3(0.0)
        g_d = ti.math.vec3(0.0)
        start = ray_start[r]
        for s in range(start, start + ray_count[r]):
            g_x = ti.math.vec3(grad_unit[s, 0], grad_unit[s, 1], grad_unit[s, 2]) * inv_extent
            g_o += g_x
            g_d += ts[s] * g_x + ti.math.vec3(grad_dirs[s, 0], grad_dirs[s, 1], grad_dirs[s, 2])
        g = near * g_o + g_d
        v = ray_view[r]
        z = ti.math.vec3(c2w[v, 0, 2], c2w[v, 1, 2], c2w[v, 2, 2])
        omega = d.cross(g) + pivot[v] * z.cross(g_o)
        for k in ti.static(range(3)):
            grad_twist[v, k] += omega[k]
            grad_twist[v, 3 + k] += g_o[k]
        dz = d.dot(z)
        grad_focal[0] += dz * (g.dot(z) - dz * g.dot(d)) + dolly[v] * z.dot(g_o)


@ti.func
def rotation_of(w: ti.math.vec3) -> ti.math.mat3:
    """exp([w]x) by Rodrigues' formula (its series near w = 0)."""
    theta2 = w.dot(w)
    a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    if theta2 > 1e-8:
        theta = ti.sqrt(theta2)
        a, b = ti.sin(theta) / theta, (1.0 - ti.cos(theta)) / theta2
    k = ti.math.mat3([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    return ti.math.eye(3) + a * k + b * (k @ k)


@kernel
def apply_twists(c2w0: ti.types.ndarray(), twist: ti.types.ndarray(), pivot: ti.types.ndarray(),
                 dolly: ti.types.ndarray(), log_focal: ti.types.ndarray(), c2w: ti.types.ndarray()):
    """c2w[v] = c2w0[v] corrected by twist[v] = (omega, v) and the focal correction rho =
    log_focal[0]: R' = exp(omega) R, c' = c + pivot[v] (exp(omega) - I) z + v
    + dolly[v] (exp(rho) - 1) exp(omega) z."""
    grow = ti.exp(log_focal[0]) - 1.0
    for view in range(c2w0.shape[0]):
        r = rotation_of(ti.math.vec3(twist[view, 0], twist[view, 1], twist[view, 2]))
        z = ti.math.vec3(c2w0[view, 0, 2], c2w0[view, 1, 2], c2w0[view, 2, 2])
        swing = pivot[view] * (r @ z - z) + dolly[view] * grow * (r @ z)
        for i, j in ti.static(ti.ndrange(3, 3)):
            acc = 0.0
            for k in ti.static(range(3)):
                acc += r[i, k] * c2w0[view, k, j]
            c2w[view, i, j] = acc
        for i in ti.static(range(3)):
            c2w[view, i, 3] = c2w0[view, i, 3] + swing[i] + twist[view, 3 + i]
        for j in ti.static(range(4)):
            c2w[view, 3, j] = c2w0[view, 3, j]


@kernel
def apply_focal(intrinsics0: ti.types.ndarray(), log_scale: ti.types.ndarray(), intrinsics: ti.types.ndarray()):
    """intrinsics = intrinsics0 (views, 4: fx, fy, cx, cy) with both focal lengths times
    exp(log_scale[0])."""
    scale = ti.exp(log_scale[0])
    for view in range(intrinsics0.shape[0]):
        intrinsics[view, 0] = intrinsics0[view, 0] * scale
        intrinsics[view, 1] = intrinsics0[view, 1] * scale
        intrinsics[view, 2] = intrinsics0[view, 2]
        intrinsics[view, 3] = intrinsics0[view, 3]


@kernel
def ray_views(order: ti.types.ndarray(), first: ti.i32, pixels_per_view: ti.i32, ray_view: ti.types.ndarray(),
              n_rays: ti.i32):
    """ray_view[r] = the training view of ray r (its pixel order[first + r], as rays.pixel_rays)."""
    for r in range(n_rays):
        ray_view[r] = order[first + r] // pixels_per_view
