"""The path tracer: one thread per pixel, `spp` stratified samples each.

Glass takes the exact Fresnel branch (reflect with probability F, else refract; total
internal reflection when F = 1), through as many interfaces as `max_bounces` allows. Diffuse
surfaces (the table, opaque objects) take direct light from the panels with a shadow ray (glass
on the way attenuates by its Fresnel transmittance but does not bend it: caustics are left
out), then one cosine-sampled bounce per `max_diffuse` for indirect light. Emission is added
only on paths with no diffuse vertex yet, so that direct light is never counted twice; lights
are therefore seen directly and in reflections on glass.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward only: halves compile time

from kernels.render.optics import fresnel_dielectric, reflect, refract
from kernels.render.scene import (KIND_LIGHT, KIND_MESH, KIND_NONE, KIND_TABLE, MAT_DIELECTRIC, PI,
                                  Scene, environment, intersect, light_normal, object_albedo,
                                  table_albedo)

EPS = wp.constant(2.0e-5)


@wp.func
def camera_dir(c2w: wp.mat44, fx: float, fy: float, cx: float, cy: float, u: float, v: float) -> wp.vec3:
    """World direction through image point (u, v) (pixels; pixel i spans [i, i+1)), OpenGL axes."""
    dc = wp.vec3((u - cx) / fx, -(v - cy) / fy, -1.0)
    dw = wp.vec3(c2w[0, 0] * dc[0] + c2w[0, 1] * dc[1] + c2w[0, 2] * dc[2],
                 c2w[1, 0] * dc[0] + c2w[1, 1] * dc[1] + c2w[1, 2] * dc[2],
                 c2w[2, 0] * dc[0] + c2w[2, 1] * dc[1] + c2w[2, 2] * dc[2])
    return wp.normalize(dw)


@wp.func
def camera_origin(c2w: wp.mat44) -> wp.vec3:
    return wp.vec3(c2w[0, 3], c2w[1, 3], c2w[2, 3])


@wp.func
def basis_from(n: wp.vec3, a: float, b: float) -> wp.vec3:
    """Cosine-weighted direction about unit normal n from two uniform numbers."""
    r = wp.sqrt(a)
    phi = 2.0 * PI * b
    x = r * wp.cos(phi)
    y = r * wp.sin(phi)
    z = wp.sqrt(wp.max(0.0, 1.0 - a))
    t = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(n[0]) > 0.9:
        t = wp.vec3(0.0, 1.0, 0.0)
    e1 = wp.normalize(wp.cross(t, n))
    e2 = wp.cross(n, e1)
    return wp.normalize(x * e1 + y * e2 + z * n)


@wp.func
def transmittance(s: Scene, o: wp.vec3, d: wp.vec3, dist: float) -> float:
    """Fraction of light that reaches o from o + dist d: 0 if an opaque surface is in the way,
    else the product of the Fresnel transmittances of the glass interfaces crossed."""
    if s.has_mesh == 0:
        return 1.0
    tr = float(1.0)
    start = o
    remaining = dist
    for _k in range(12):
        q = wp.mesh_query_ray(s.mesh, start, d, remaining)
        if not q.result:
            return tr
        obj = s.face_object[q.face]
        if s.obj_material[obj] != MAT_DIELECTRIC:
            return 0.0
        # The shadow ray goes straight on, so at an exit its angle is not the refracted one and
        # could fall past the critical angle; take each interface's transmittance as if entering
        # (Fresnel is reciprocal, so that is exact for the real refracted pair).
        cos_i = wp.abs(wp.dot(d, q.normal))
        tr = tr * (1.0 - fresnel_dielectric(cos_i, 1.0 / s.obj_ior[obj]))
        start = start + (q.t + EPS) * d
        remaining = remaining - q.t - EPS
        if remaining <= 0.0:
            return tr
    return tr


@wp.func
def light_sample(s: Scene, p: wp.vec3, n: wp.vec3, x: float, ra: float, rb: float) -> wp.vec3:
    """One light sample (x picks the light by power, ra and rb the point on it): the light a
    diffuse point p with normal n receives, already divided by pi (so times albedo it is the
    reflected radiance)."""
    i = int(0)
    for k in range(s.n_lights):
        if x >= s.light_cdf[k]:
            i = k + 1
    i = wp.min(i, s.n_lights - 1)
    prev = float(0.0)
    if i > 0:
        prev = s.light_cdf[i - 1]
    p_pick = s.light_cdf[i] - prev
    u = s.light_u[i]
    v = s.light_v[i]
    q = s.light_center[i] + (2.0 * ra - 1.0) * u + (2.0 * rb - 1.0) * v
    area = 4.0 * wp.length(wp.cross(u, v))
    to = q - p
    dist2 = wp.dot(to, to)
    dist = wp.sqrt(dist2)
    wi = to / dist
    cos_s = wp.dot(n, wi)
    cos_l = -wp.dot(light_normal(s, i), wi)
    if cos_s <= 0.0 or cos_l <= 0.0 or p_pick <= 0.0:
        return wp.vec3(0.0)
    tr = transmittance(s, p + EPS * n, wi, dist - 2.0 * EPS)
    if tr <= 0.0:
        return wp.vec3(0.0)
    return s.light_radiance[i] * (tr * cos_s * cos_l * area / (dist2 * p_pick * PI))


@wp.func
def direct_light(s: Scene, p: wp.vec3, n: wp.vec3, albedo: wp.vec3, count: int, rng_seed: int) -> wp.vec3:
    """Direct light reflected by a diffuse point, from `count` light samples stratified over the
    lights' power. (Warp passes scalars by value, so the samples draw from their own generator.)"""
    if s.n_lights == 0 or count < 1:
        return wp.vec3(0.0)
    state = wp.rand_init(rng_seed)
    acc = wp.vec3(0.0)
    for j in range(count):
        x = (float(j) + wp.randf(state)) / float(count)
        acc = acc + light_sample(s, p, n, x, wp.randf(state), wp.randf(state))
    return wp.cw_mul(albedo, acc) / float(count)


@wp.func
def trace(s: Scene, o: wp.vec3, d: wp.vec3, max_bounces: int, max_diffuse: int, light_samples: int,
          seed: int, path: int) -> wp.vec3:
    """Radiance arriving at o from direction -d along one random path (numbered `path`)."""
    state = wp.rand_init(seed, path)
    radiance = wp.vec3(0.0)
    throughput = wp.vec3(1.0)
    specular_only = int(1)
    diffuse_vertices = int(0)
    for _bounce in range(max_bounces + 1):
        h = intersect(s, o, d, 1)
        if h.kind == KIND_NONE:
            radiance = radiance + wp.cw_mul(throughput, environment(s, d))
            break
        if h.kind == KIND_LIGHT:
            if specular_only != 0 and wp.dot(d, h.n) < 0.0:
                radiance = radiance + wp.cw_mul(throughput, s.light_radiance[h.light])
            break
        dielectric = int(0)
        if h.kind == KIND_MESH:
            if s.obj_material[h.obj] == MAT_DIELECTRIC:
                dielectric = 1
        if dielectric != 0:
            n = h.n
            eta = 1.0 / s.obj_ior[h.obj]
            if wp.dot(d, n) > 0.0:  # leaving the solid
                n = -n
                eta = s.obj_ior[h.obj]
            cos_i = -wp.dot(d, n)
            f = fresnel_dielectric(cos_i, eta)
            if wp.randf(state) < f:
                d = reflect(d, n)
                o = h.p + EPS * n
            else:
                d = refract(d, n, eta)
                o = h.p - EPS * n
            continue
        # A diffuse surface: the table or an opaque object.
        n = h.n
        if wp.dot(d, n) > 0.0:
            n = -n
        albedo = wp.vec3(0.0)
        if h.kind == KIND_TABLE:
            albedo = table_albedo(s, h.p)
        else:
            albedo = object_albedo(s, h.obj, h.p)
        count = 1
        if diffuse_vertices == 0:
            count = light_samples  # the vertex the camera sees gets several light samples
        radiance = radiance + wp.cw_mul(throughput, direct_light(s, h.p, n, albedo, count, wp.randi(state)))
        diffuse_vertices += 1
        if diffuse_vertices > max_diffuse:
            break
        throughput = wp.cw_mul(throughput, albedo)
        specular_only = 0
        d = basis_from(n, wp.randf(state), wp.randf(state))
        o = h.p + EPS * n
    return radiance


@wp.kernel
def render_view(s: Scene, c2w: wp.mat44, fx: float, fy: float, cx: float, cy: float,
                width: int, spp: int, max_bounces: int, max_diffuse: int, light_samples: int, seed: int,
                out: wp.array(dtype=wp.vec3)):
    """out[(row, col) flattened] = mean linear radiance over spp stratified samples."""
    tid = wp.tid()
    col = tid % width
    row = tid / width
    state = wp.rand_init(seed, tid)
    strata = int(wp.ceil(wp.sqrt(float(spp))))
    acc = wp.vec3(0.0)
    o = camera_origin(c2w)
    for k in range(spp):
        jx = (float(k % strata) + wp.randf(state)) / float(strata)
        jy = (float((k / strata) % strata) + wp.randf(state)) / float(strata)
        d = camera_dir(c2w, fx, fy, cx, cy, float(col) + jx, float(row) + jy)
        acc = acc + trace(s, o, d, max_bounces, max_diffuse, light_samples, seed + 1, tid * spp + k)
    out[tid] = acc / float(spp)
