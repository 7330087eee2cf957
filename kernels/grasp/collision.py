"""Swept parallel-jaw gripper vs. point cloud and table plane.

Grasp frame: x = closing axis, z = approach direction (the way the gripper moves), y = z cross x;
origin at the grasp centre. The gripper is three boxes: two fingers, whose tips sit at
z = tip and which span [tip - finger_length, tip] along z, with inner faces at |x| = inner and
outer faces at |x| = inner + finger_thickness, |y| <= finger_width / 2; and the palm, spanning
[tip - finger_length - palm_depth, tip - finger_length] along z, |x| <= palm_x / 2,
|y| <= palm_y / 2.

The approach sweeps the gripper along z from z offset -reach to 0. A box swept along one of its
own axes is again a box, longer by the sweep: its z range becomes [z_min - reach, z_max]. So each
point is tested once per box, with no loop over sweep steps.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward only: halves compile time


@wp.func
def in_swept_gripper(q: wp.vec3, inner: float, thick: float, half_fw: float, tip: float, length: float,
                     half_px: float, half_py: float, depth: float, reach: float, margin: float) -> int:
    """1 if grasp-frame point q lies in a finger or the palm swept back by `reach` (each box inflated by
    margin), else 0."""
    ax = wp.abs(q[0])
    ay = wp.abs(q[1])
    z = q[2]
    base = tip - length  # where fingers meet the palm
    if z <= tip + margin and z >= base - reach - margin:
        if ay <= half_fw + margin and ax >= inner - margin and ax <= inner + thick + margin:
            return 1
    if z <= base + margin and z >= base - depth - reach - margin:
        if ax <= half_px + margin and ay <= half_py + margin:
            return 1
    return 0


@wp.func
def box_lowest_z(centre_z: float, bx: float, by: float, bz: float, hx: float, hy: float, hz: float,
                 x: wp.vec3, y: wp.vec3, z: wp.vec3) -> float:
    """World z of the lowest corner of a box centred at grasp-frame (bx, by, bz), half extents (hx, hy, hz)."""
    cz = centre_z + bx * x[2] + by * y[2] + bz * z[2]
    return cz - hx * wp.abs(x[2]) - hy * wp.abs(y[2]) - hz * wp.abs(z[2])


@wp.kernel
def point_hits_per_grasp(centres: wp.array(dtype=wp.vec3), xs: wp.array(dtype=wp.vec3),
                         ys: wp.array(dtype=wp.vec3), zs: wp.array(dtype=wp.vec3),
                         widths: wp.array(dtype=wp.float32), points: wp.array(dtype=wp.vec3),
                         clearance: float, thick: float, finger_w: float, length: float, tip: float,
                         palm_x: float, palm_y: float, depth: float, reach: float, margin: float,
                         max_hits: int, point_hits: wp.array(dtype=wp.int32)):
    """One thread per grasp, looping over all points. Counting stops at max_hits when max_hits > 0."""
    i = wp.tid()
    c = centres[i]
    x = xs[i]
    y = ys[i]
    z = zs[i]
    inner = widths[i] * 0.5 + clearance
    half_fw = finger_w * 0.5
    half_px = palm_x * 0.5
    half_py = palm_y * 0.5
    # bounds of the union of the swept boxes, for a cheap reject
    bx = wp.max(inner + thick, half_px) + margin
    by = wp.max(half_fw, half_py) + margin
    z_hi = tip + margin
    z_lo = tip - length - depth - reach - margin
    hits = int(0)  # a dynamic variable: Warp refuses to mutate a bare constant in a loop
    for j in range(points.shape[0]):
        r = points[j] - c
        qz = wp.dot(r, z)
        if qz > z_hi or qz < z_lo:
            continue
        qx = wp.dot(r, x)
        if wp.abs(qx) > bx:
            continue
        qy = wp.dot(r, y)
        if wp.abs(qy) > by:
            continue
        hits = hits + in_swept_gripper(wp.vec3(qx, qy, qz), inner, thick, half_fw, tip, length,
                                 half_px, half_py, depth, reach, margin)
        if max_hits > 0 and hits >= max_hits:
            break
    point_hits[i] = hits


@wp.kernel
def point_hits_pairs(centres: wp.array(dtype=wp.vec3), xs: wp.array(dtype=wp.vec3),
                     ys: wp.array(dtype=wp.vec3), zs: wp.array(dtype=wp.vec3),
                     widths: wp.array(dtype=wp.float32), points: wp.array(dtype=wp.vec3),
                     clearance: float, thick: float, finger_w: float, length: float, tip: float,
                     palm_x: float, palm_y: float, depth: float, reach: float, margin: float,
                     point_hits: wp.array(dtype=wp.int32)):
    """One thread per (grasp, point) pair, launched with dim (n_grasps, n_points); point_hits must
    start at zero. Suits GPUs, where one thread per grasp leaves most of the device idle."""
    i, j = wp.tid()
    r = points[j] - centres[i]
    q = wp.vec3(wp.dot(r, xs[i]), wp.dot(r, ys[i]), wp.dot(r, zs[i]))
    h = in_swept_gripper(q, widths[i] * 0.5 + clearance, thick, finger_w * 0.5, tip, length,
                         palm_x * 0.5, palm_y * 0.5, depth, reach, margin)
    if h != 0:
        wp.atomic_add(point_hits, i, h)


@wp.kernel
def table_hits(centres: wp.array(dtype=wp.vec3), xs: wp.array(dtype=wp.vec3),
               ys: wp.array(dtype=wp.vec3), zs: wp.array(dtype=wp.vec3),
               widths: wp.array(dtype=wp.float32), clearance: float, thick: float, finger_w: float,
               length: float, tip: float, palm_x: float, palm_y: float, depth: float, reach: float,
               table_z: float, table_hit: wp.array(dtype=wp.int32)):
    """1 where a box corner at the grasp pose or at the start of the approach (grasp pose - reach * z)
    lies below world z = table_z. The sweep is straight, so these two poses bound it."""
    i = wp.tid()
    c = centres[i]
    x = xs[i]
    y = ys[i]
    z = zs[i]
    fx = widths[i] * 0.5 + clearance + thick * 0.5
    hz = length * 0.5
    low = box_lowest_z(c[2], fx, 0.0, tip - hz, thick * 0.5, finger_w * 0.5, hz, x, y, z)
    low = wp.min(low, box_lowest_z(c[2], -fx, 0.0, tip - hz, thick * 0.5, finger_w * 0.5, hz, x, y, z))
    low = wp.min(low, box_lowest_z(c[2], 0.0, 0.0, tip - length - depth * 0.5, palm_x * 0.5, palm_y * 0.5,
                                   depth * 0.5, x, y, z))
    low = wp.min(low, low - reach * z[2])  # start pose: lower only when the approach points up
    table_hit[i] = 0
    if low < table_z:
        table_hit[i] = 1
