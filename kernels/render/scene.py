"""The scene as the kernels see it, and ray-scene intersection.

Surfaces: one `wp.Mesh` holding every object (per-face object index, per-object material),
the table top (the plane z = 0 inside |x|, |y| <= table_half, with the printed board texture
and a wood pattern around it), emissive rectangular lights (one-sided, facing down), and a
procedural environment seen by rays that leave the scene.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward only: halves compile time

KIND_NONE = wp.constant(0)
KIND_MESH = wp.constant(1)
KIND_TABLE = wp.constant(2)
KIND_LIGHT = wp.constant(3)

MAT_DIFFUSE = wp.constant(0)
MAT_DIELECTRIC = wp.constant(1)

PI = wp.constant(3.14159265358979)


@wp.struct
class Scene:
    mesh: wp.uint64
    has_mesh: wp.int32
    face_object: wp.array(dtype=wp.int32)
    """(n_faces,) object index of each triangle."""
    obj_material: wp.array(dtype=wp.int32)
    """(n_objects,) MAT_DIFFUSE or MAT_DIELECTRIC."""
    obj_ior: wp.array(dtype=wp.float32)
    obj_color: wp.array(dtype=wp.vec3)
    """Diffuse albedo (linear RGB)."""
    obj_checker: wp.array(dtype=wp.float32)
    """Size of a 3D checker pattern on diffuse objects (0: plain colour)."""
    table_half: wp.vec2
    board_tex: wp.array2d(dtype=wp.vec3)
    """(rows, cols) linear albedo of the printed board; row 0 at board_min.y."""
    board_min: wp.vec2
    board_size: wp.vec2
    light_center: wp.array(dtype=wp.vec3)
    light_u: wp.array(dtype=wp.vec3)
    """Half-edge vectors: the panel is center + a u + b v for a, b in [-1, 1]."""
    light_v: wp.array(dtype=wp.vec3)
    light_radiance: wp.array(dtype=wp.vec3)
    light_cdf: wp.array(dtype=wp.float32)
    """(n_lights,) cumulative probability of picking each light for direct lighting (by power)."""
    n_lights: wp.int32
    env_scale: wp.float32


@wp.struct
class Hit:
    kind: wp.int32
    t: wp.float32
    p: wp.vec3
    n: wp.vec3
    """Geometric normal, outward for meshes (their winding), +z for the table, emitting side for lights."""
    obj: wp.int32
    light: wp.int32


@wp.func
def light_hit(s: Scene, i: int, o: wp.vec3, d: wp.vec3, t_max: float) -> float:
    """Distance to light panel i along the ray, or -1."""
    c = s.light_center[i]
    u = s.light_u[i]
    v = s.light_v[i]
    n = wp.normalize(wp.cross(u, v))
    denom = wp.dot(d, n)
    if wp.abs(denom) < 1.0e-9:
        return -1.0
    t = wp.dot(c - o, n) / denom
    if t <= 1.0e-6 or t >= t_max:
        return -1.0
    q = o + t * d - c
    a = wp.dot(q, u) / wp.dot(u, u)
    b = wp.dot(q, v) / wp.dot(v, v)
    if wp.abs(a) > 1.0 or wp.abs(b) > 1.0:
        return -1.0
    return t


@wp.func
def light_normal(s: Scene, i: int) -> wp.vec3:
    """The side a panel emits to (built so that lights face down at the table)."""
    return wp.normalize(wp.cross(s.light_u[i], s.light_v[i]))


@wp.func
def intersect(s: Scene, o: wp.vec3, d: wp.vec3, with_lights: int) -> Hit:
    h = Hit()
    h.kind = KIND_NONE
    h.t = 1.0e10
    h.obj = -1
    h.light = -1
    if s.has_mesh != 0:
        q = wp.mesh_query_ray(s.mesh, o, d, h.t)
        if q.result:
            h.kind = KIND_MESH
            h.t = q.t
            h.n = q.normal
            h.obj = s.face_object[q.face]
    # Objects rest on the table, so a ray leaving a glass base starts a hair below z = 0
    # (the surface offset); it still meets the table.
    if d[2] < 0.0 and o[2] > -1.0e-3:
        t = wp.max(-o[2] / d[2], 0.0)
        if t < h.t:
            p = o + t * d
            if wp.abs(p[0]) <= s.table_half[0] and wp.abs(p[1]) <= s.table_half[1]:
                h.kind = KIND_TABLE
                h.t = t
                h.n = wp.vec3(0.0, 0.0, 1.0)
                h.obj = -1
    if with_lights != 0:
        for i in range(s.n_lights):
            t = light_hit(s, i, o, d, h.t)
            if t > 0.0:
                h.kind = KIND_LIGHT
                h.t = t
                h.n = light_normal(s, i)
                h.light = i
    h.p = o + h.t * d
    return h


@wp.func
def wood(x: float, y: float) -> wp.vec3:
    """A procedural wood-grain albedo."""
    warp_ = 0.03 * wp.sin(5.0 * y + 2.0 * wp.sin(3.0 * x)) + 0.006 * wp.sin(29.0 * y)
    ring = 0.5 + 0.5 * wp.sin(2.0 * PI * (x + warp_) / 0.05)
    ring = ring * ring
    light = wp.vec3(0.55, 0.36, 0.20)
    dark = wp.vec3(0.33, 0.19, 0.09)
    return light * (1.0 - ring) + dark * ring


@wp.func
def table_albedo(s: Scene, p: wp.vec3) -> wp.vec3:
    rows = s.board_tex.shape[0]
    cols = s.board_tex.shape[1]
    fx = (p[0] - s.board_min[0]) / s.board_size[0]
    fy = (p[1] - s.board_min[1]) / s.board_size[1]
    if fx >= 0.0 and fx < 1.0 and fy >= 0.0 and fy < 1.0 and rows > 0:
        c = wp.min(int(fx * float(cols)), cols - 1)
        r = wp.min(int(fy * float(rows)), rows - 1)
        return s.board_tex[r, c]
    return wood(p[0], p[1])


@wp.func
def object_albedo(s: Scene, obj: int, p: wp.vec3) -> wp.vec3:
    c = s.obj_color[obj]
    size = s.obj_checker[obj]
    if size > 0.0:
        k = int(wp.floor(p[0] / size)) + int(wp.floor(p[1] / size)) + int(wp.floor(p[2] / size))
        if k % 2 != 0:
            return 0.35 * c
    return c


@wp.func
def environment(s: Scene, d: wp.vec3) -> wp.vec3:
    """Radiance from far away: a dim room with panelled walls, so reflections carry detail."""
    elev = d[2]
    az = wp.atan2(d[1], d[0])
    panels = 0.5 + 0.5 * wp.sign(wp.sin(9.0 * az))
    bands = 0.5 + 0.5 * wp.sign(wp.sin(14.0 * elev))
    wall = wp.vec3(0.55, 0.58, 0.62) * (0.55 + 0.45 * panels) * (0.7 + 0.3 * bands)
    ceiling = wp.vec3(0.8, 0.8, 0.78)
    floor = wp.vec3(0.25, 0.22, 0.2)
    c = wall
    if elev > 0.6:
        c = ceiling
    if elev < -0.2:
        c = floor
    return s.env_scale * c
