"""Per-pixel probes along the straight ray through each pixel centre: ground-truth depth and
object masks, and the structured-light depth sensor model.

Depths are z-depths along the camera's optical axis (metres); NaN where nothing was found.
Object ids: 0 for the table and background, i + 1 for object i.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward only: halves compile time

from kernels.render.optics import fresnel_dielectric, reflect, refract
from kernels.render.pathtrace import EPS, camera_dir, camera_origin
from kernels.render.scene import KIND_LIGHT, KIND_MESH, KIND_NONE, MAT_DIELECTRIC, Scene, intersect


@wp.func
def forward_axis(c2w: wp.mat44) -> wp.vec3:
    return -wp.vec3(c2w[0, 2], c2w[1, 2], c2w[2, 2])


@wp.kernel
def ground_truth(s: Scene, c2w: wp.mat44, fx: float, fy: float, cx: float, cy: float, width: int,
                 depth_first: wp.array(dtype=wp.float32), depth_opaque: wp.array(dtype=wp.float32),
                 object_id: wp.array(dtype=wp.int32)):
    """First surface hit (glass included), first opaque surface (straight through glass), mask."""
    tid = wp.tid()
    col = tid % width
    row = tid / width
    o = camera_origin(c2w)
    d = camera_dir(c2w, fx, fy, cx, cy, float(col) + 0.5, float(row) + 0.5)
    fwd = wp.dot(d, forward_axis(c2w))
    nan = wp.nan
    depth_first[tid] = nan
    depth_opaque[tid] = nan
    object_id[tid] = 0
    travelled = float(0.0)
    first = int(1)
    for _k in range(32):
        h = intersect(s, o, d, 0)
        if h.kind == KIND_NONE:
            return
        travelled = travelled + h.t
        if first != 0:
            depth_first[tid] = travelled * fwd
            if h.kind == KIND_MESH:
                object_id[tid] = h.obj + 1
            first = 0
        if h.kind != KIND_MESH:
            depth_opaque[tid] = travelled * fwd
            return
        if s.obj_material[h.obj] != MAT_DIELECTRIC:
            depth_opaque[tid] = travelled * fwd
            return
        o = h.p + EPS * d
        travelled = travelled + EPS


@wp.kernel
def structured_light(s: Scene, c2w: wp.mat44, fx: float, fy: float, cx: float, cy: float, width: int,
                     projector: wp.vec3, cos_grazing: float, highlight_radiance: float,
                     min_range: float, max_range: float, noise_sigma: float, seed: int,
                     depth: wp.array(dtype=wp.float32)):
    """A structured-light depth camera's view of glass (the PhoXi column of Dex-NeRF's Table 1).

    Transparent surfaces do not scatter the projected pattern, so the sensor sees through them
    to the first opaque surface behind (the straight ray: the small shift refraction causes is
    not modelled) and reports that depth. It reports nothing (NaN) where
      - the ray meets a glass surface at a grazing angle (|cos| < cos_grazing), where the
        pattern is scrambled by strong reflection and refraction;
      - the camera would see a specular highlight on glass: the mirror direction at the first
        glass surface reaches a light whose radiance exceeds highlight_radiance;
      - the opaque point is hidden from the projector (an occlusion shadow), or lies outside
        [min_range, max_range].
    Valid depths get Gaussian noise of noise_sigma metres.
    """
    tid = wp.tid()
    col = tid % width
    row = tid / width
    o = camera_origin(c2w)
    d = camera_dir(c2w, fx, fy, cx, cy, float(col) + 0.5, float(row) + 0.5)
    fwd = wp.dot(d, forward_axis(c2w))
    depth[tid] = wp.nan
    travelled = float(0.0)
    first_glass = int(1)
    for _k in range(32):
        h = intersect(s, o, d, 0)
        if h.kind == KIND_NONE:
            return
        travelled = travelled + h.t
        glass = int(0)
        if h.kind == KIND_MESH:
            if s.obj_material[h.obj] == MAT_DIELECTRIC:
                glass = 1
        if glass == 0:
            # An opaque surface: is it lit by the projector?
            to = projector - h.p
            dist = wp.length(to)
            wi = to / dist
            n = h.n
            if wp.dot(n, d) > 0.0:
                n = -n
            if wp.dot(n, wi) <= 0.0:
                return
            start = h.p + EPS * n
            for _j in range(32):
                b = intersect(s, start, wi, 0)
                if b.kind == KIND_NONE or b.t >= wp.length(projector - start):
                    break
                if b.kind != KIND_MESH:
                    return
                if s.obj_material[b.obj] != MAT_DIELECTRIC:
                    return
                start = b.p + EPS * wi
            z = travelled * fwd
            if z < min_range or z > max_range:
                return
            state = wp.rand_init(seed, tid)
            depth[tid] = z + noise_sigma * wp.randn(state)
            return
        n = h.n
        if wp.dot(d, n) > 0.0:
            n = -n
        if -wp.dot(d, n) < cos_grazing:
            return
        if first_glass != 0:
            first_glass = 0
            r = reflect(d, n)
            l = intersect(s, h.p + EPS * n, r, 1)
            if l.kind == KIND_LIGHT:
                eta = 1.0 / s.obj_ior[h.obj]
                seen = fresnel_dielectric(-wp.dot(d, n), eta) * wp.max(
                    s.light_radiance[l.light][0], wp.max(s.light_radiance[l.light][1], s.light_radiance[l.light][2]))
                if seen > highlight_radiance:
                    return
        o = h.p + EPS * d
        travelled = travelled + EPS


@wp.kernel
def refraction_path(s: Scene, origins: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3), max_interfaces: int,
                    out_origin: wp.array(dtype=wp.vec3), out_dir: wp.array(dtype=wp.vec3),
                    out_count: wp.array(dtype=wp.int32)):
    """Follow each ray through the objects' interfaces on the refracted branch (reflecting only
    under total internal reflection) until it leaves them all: its last point and direction,
    and how many interfaces it met. A check of the optics on known shapes."""
    tid = wp.tid()
    o = origins[tid]
    d = wp.normalize(dirs[tid])
    count = int(0)
    for _k in range(max_interfaces):
        q = wp.mesh_query_ray(s.mesh, o, d, 1.0e6)
        if not q.result:
            break
        count += 1
        obj = s.face_object[q.face]
        p = o + q.t * d
        n = q.normal
        eta = 1.0 / s.obj_ior[obj]
        if wp.dot(d, n) > 0.0:
            n = -n
            eta = s.obj_ior[obj]
        if fresnel_dielectric(-wp.dot(d, n), eta) >= 1.0:
            d = reflect(d, n)
            o = p + EPS * n
        else:
            d = refract(d, n, eta)
            o = p - EPS * n
    out_origin[tid] = o
    out_dir[tid] = d
    out_count[tid] = count
