"""Multiresolution hash encoding (Instant-NGP): forward gather and backward scatter.

Shapes: points (n, 3) in [0, 1]^3 (the scene box, normalised); table (L, T, F) with T a power of
two; resolution (L, 3) int32, the cells per side along each axis at each level (fewer along a
short axis of the box, so that cells are cubes: FieldConfig.aspect); features (n, L * F),
level-major.
A level whose vertices fit in T is indexed densely, others through the spatial hash
with the paper's primes (1, 2654435761, 805459861). The 8 cell corners and the F features (a
compile-time constant, so a level's features sit in registers) are unrolled; the levels are a
parallel loop (unrolling them multiplies compile time for no gain). The backward's scatter on a
GPU sums runs of consecutive samples in one cell before its atomic adds (encode_backward).
"""

import taichi as ti

from kernels.launch import kernel
from kernels.nerf.device import on_cpu


@ti.func
def vertex_index(c: ti.math.ivec3, res: ti.math.ivec3, size: ti.i32) -> ti.i32:
    side = res + 1
    idx = 0
    # The vertex count in 64 bits: at 1291 cells a side and beyond it overflows 32.
    if ti.i64(side[0]) * side[1] * side[2] <= size:
        idx = c[0] + side[0] * (c[1] + side[1] * c[2])
    else:
        h = ti.u32(c[0]) ^ (ti.u32(c[1]) * ti.u32(2654435761)) ^ (ti.u32(c[2]) * ti.u32(805459861))
        idx = ti.i32(h & ti.u32(size - 1))  # table sizes are powers of two: a mask, not a division
    return idx


@ti.func
def corner_weight(frac, corner: ti.template()):
    """Trilinear weight of cell corner `corner` (bits: x, y, z) at position `frac` in the cell."""
    w = 1.0
    for d in ti.static(range(3)):
        w *= frac[d] if (corner >> d) & 1 == 1 else 1.0 - frac[d]
    return w


@ti.func
def corner_offset(corner: ti.template()):
    return ti.math.ivec3(corner & 1, (corner >> 1) & 1, (corner >> 2) & 1)


def encode_forward(points, table, resolution, features, n: int) -> None:
    _encode_forward(points, table, resolution, features, n, table.shape[2])


RUN = 16
"""Consecutive samples one GPU thread scatters at a level (encode_backward)."""


def encode_backward(points, grad_features, resolution, grad_table, n: int, per_level: bool | None = None,
                    table=None, grad_points=None, grad_points_levels=None) -> None:
    """grad_table += d loss / d table: the 8 corner weights scattered into the table.

    With `table` and `grad_points` (n, 3) given it also writes grad_points = d loss / d points,
    as encode_input_backward does: on the per-level path, given `grad_points_levels` (levels,
    >= n, 3) as scratch, in the same pass over the samples (their cells and corners found once
    for both: a training step that moves the cameras 15 % faster on 2 x64 cores); elsewhere
    encode_input_backward runs after it.

    On a GPU a thread takes a run of RUN consecutive samples at one level and adds their
    gradients up while they stay in one cell, scattering atomically when the cell changes: a
    ray's samples come one after another (1.5 mm apart in training), so at the coarse levels
    (the default field's 16 to 95 cells over the default scene's 0.8 m: 8-50 mm a cell) a run
    stays in one or two cells, and a thread's 16 atomic adds a corner-feature stand for up to 16
    samples' (where one thread a sample had every lane of a warp add to the same few corners at
    once). On a CPU (or with `per_level`) each level is one task that owns its slice of the
    table and adds without atomics: 1.7x faster on 2 x64 cores, and the sums come out in a fixed
    order."""
    if per_level is None:
        per_level = on_cpu()
    width = grad_table.shape[2]
    if per_level and grad_points is not None and grad_points_levels is not None:
        _encode_backward_per_level_inputs(points, grad_features, resolution, grad_table, table, grad_points_levels, n,
                                          width)
        _sum_levels(grad_points_levels, grad_points, n)
        return
    if per_level:
        _encode_backward_per_level(points, grad_features, resolution, grad_table, n, width)
    else:
        _encode_backward(points, grad_features, resolution, grad_table, n, width, RUN)
    if grad_points is not None:
        encode_input_backward(points, table, resolution, grad_features, grad_points, n, width)


@ti.func
def level_cell(points: ti.template(), i, res):
    """(cell's lower corner, position within the cell) of sample i at a level of `res` (ivec3) cells."""
    p = ti.math.vec3(points[i, 0], points[i, 1], points[i, 2]) * ti.cast(res, ti.f32)
    base = ti.min(ti.max(ti.floor(p, ti.i32), 0), res - 1)
    return base, p - base


@ti.func
def level_resolution(resolution: ti.template(), l):
    """Cells per side along each axis at level l."""
    return ti.math.ivec3(resolution[l, 0], resolution[l, 1], resolution[l, 2])


@kernel
def _encode_forward(points: ti.types.ndarray(), table: ti.types.ndarray(), resolution: ti.types.ndarray(),
                    features: ti.types.ndarray(), n: ti.i32, width: ti.template()):
    levels, size = table.shape[0], table.shape[1]
    for i, l in ti.ndrange(n, levels):
        res = level_resolution(resolution, l)
        base, frac = level_cell(points, i, res)
        acc = ti.Vector.zero(float, width)
        for corner in ti.static(range(8)):
            w = corner_weight(frac, corner)
            idx = vertex_index(base + corner_offset(corner), res, size)
            for f in ti.static(range(width)):
                acc[f] += w * table[l, idx, f]
        for f in ti.static(range(width)):
            features[i, l * width + f] = acc[f]


@ti.func
def level_gradient(grad_features: ti.template(), i, l, width: ti.template()):
    """(sample i's feature gradient at level l, whether any of it is nonzero)."""
    g = ti.Vector.zero(float, width)
    nonzero = False
    for f in ti.static(range(width)):
        g[f] = grad_features[i, l * width + f]
        nonzero = nonzero or g[f] != 0.0
    return g, nonzero


@ti.func
def scatter_sample(points: ti.template(), grad_features: ti.template(), grad_table: ti.template(), i, l, res,
                   size, width: ti.template()):
    """Add sample i's feature gradient at level l to the 8 corners of its cell (skipped when it
    is zero), by a task that owns the level."""
    g, nonzero = level_gradient(grad_features, i, l, width)
    if nonzero:
        base, frac = level_cell(points, i, res)
        for corner in ti.static(range(8)):
            w = corner_weight(frac, corner)
            idx = vertex_index(base + corner_offset(corner), res, size)
            for f in ti.static(range(width)):
                grad_table[l, idx, f] = grad_table[l, idx, f] + w * g[f]


@kernel
def _encode_backward(points: ti.types.ndarray(), grad_features: ti.types.ndarray(), resolution: ti.types.ndarray(),
                     grad_table: ti.types.ndarray(), n: ti.i32, width: ti.template(), run: ti.template()):
    """One thread a (run of `run` samples, level): the corner gradients summed in registers
    while the samples stay in one cell, added atomically when it changes and at the run's end."""
    levels, size = grad_table.shape[0], grad_table.shape[1]
    for r, l in ti.ndrange((n + run - 1) // run, levels):
        res = level_resolution(resolution, l)
        cell = ti.math.ivec3(-1, -1, -1)  # none yet
        acc = ti.Matrix.zero(float, 8, width)
        for i in range(r * run, ti.min(r * run + run, n)):
            g, nonzero = level_gradient(grad_features, i, l, width)
            if nonzero:
                base, frac = level_cell(points, i, res)
                if base[0] != cell[0] or base[1] != cell[1] or base[2] != cell[2]:
                    add_corners(grad_table, acc, cell, l, res, size, width)
                    acc = ti.Matrix.zero(float, 8, width)
                    cell = base
                for corner in ti.static(range(8)):
                    w = corner_weight(frac, corner)
                    for f in ti.static(range(width)):
                        acc[corner, f] += w * g[f]
        add_corners(grad_table, acc, cell, l, res, size, width)


@ti.func
def add_corners(grad_table: ti.template(), acc, cell, l, res, size, width: ti.template()):
    """grad_table at the 8 corners of `cell` at level l += acc (corner, feature), atomically;
    nothing for no cell (a first coordinate of -1)."""
    if cell[0] >= 0:
        for corner in ti.static(range(8)):
            idx = vertex_index(cell + corner_offset(corner), res, size)
            for f in ti.static(range(width)):
                grad_table[l, idx, f] += acc[corner, f]


@kernel
def _encode_backward_per_level(points: ti.types.ndarray(), grad_features: ti.types.ndarray(),
                               resolution: ti.types.ndarray(), grad_table: ti.types.ndarray(), n: ti.i32,
                               width: ti.template()):
    levels, size = grad_table.shape[0], grad_table.shape[1]
    for l in range(levels):  # parallel over levels; the samples of a level run in order
        res = level_resolution(resolution, l)
        for i in range(n):
            scatter_sample(points, grad_features, grad_table, i, l, res, size, width)


@ti.func
def corner_weight_gradient(frac, corner: ti.template()) -> ti.math.vec3:
    """d corner_weight(frac, corner) / d frac."""
    g = ti.math.vec3(1.0)
    for d in ti.static(range(3)):
        for e in ti.static(range(3)):
            if ti.static(d == e):
                g[d] *= 1.0 if (corner >> e) & 1 == 1 else -1.0
            else:
                g[d] *= frac[e] if (corner >> e) & 1 == 1 else 1.0 - frac[e]
    return g


@kernel
def encode_input_backward(points: ti.types.ndarray(), table: ti.types.ndarray(), resolution: ti.types.ndarray(),
                          grad_features: ti.types.ndarray(), grad_points: ti.types.ndarray(), n: ti.i32,
                          width: ti.template()):
    """grad_points (n, 3) = d loss / d points (box-normalised) from the features' gradient: the
    trilinear weights' derivative within each level's cell, times its cells per side (for
    refining the cameras the samples' rays come from). Where a point leaves [0, 1] its cell is
    clamped, as the forward's is."""
    levels, size = table.shape[0], table.shape[1]
    for i in range(n):
        acc = ti.math.vec3(0.0)
        for l in range(levels):
            res = level_resolution(resolution, l)
            g, nonzero = level_gradient(grad_features, i, l, width)
            if nonzero:
                base, frac = level_cell(points, i, res)
                for corner in ti.static(range(8)):
                    dw = corner_weight_gradient(frac, corner)
                    idx = vertex_index(base + corner_offset(corner), res, size)
                    value = 0.0
                    for f in ti.static(range(width)):
                        value += g[f] * table[l, idx, f]
                    acc += value * dw * ti.cast(res, ti.f32)
        for d in ti.static(range(3)):
            grad_points[i, d] = acc[d]


@kernel
def _encode_backward_per_level_inputs(points: ti.types.ndarray(), grad_features: ti.types.ndarray(),
                                      resolution: ti.types.ndarray(), grad_table: ti.types.ndarray(),
                                      table: ti.types.ndarray(), grad_points_levels: ti.types.ndarray(), n: ti.i32,
                                      width: ti.template()):
    """_encode_backward_per_level, and each level's share of d loss / d points into
    grad_points_levels[l] (encode_input_backward's terms, summed over levels by _sum_levels)."""
    levels, size = grad_table.shape[0], grad_table.shape[1]
    for l in range(levels):  # parallel over levels; the samples of a level run in order
        res = level_resolution(resolution, l)
        scale = ti.cast(res, ti.f32)
        for i in range(n):
            g, nonzero = level_gradient(grad_features, i, l, width)
            acc = ti.math.vec3(0.0)
            if nonzero:
                base, frac = level_cell(points, i, res)
                for corner in ti.static(range(8)):
                    w = corner_weight(frac, corner)
                    dw = corner_weight_gradient(frac, corner)
                    idx = vertex_index(base + corner_offset(corner), res, size)
                    value = 0.0
                    for f in ti.static(range(width)):
                        grad_table[l, idx, f] = grad_table[l, idx, f] + w * g[f]
                        value += g[f] * table[l, idx, f]
                    acc += value * dw * scale
            for d in ti.static(range(3)):
                grad_points_levels[l, i, d] = acc[d]


@kernel
def _sum_levels(grad_points_levels: ti.types.ndarray(), grad_points: ti.types.ndarray(), n: ti.i32):
    """grad_points[i] = the sum over levels of grad_points_levels[l, i]."""
    for i in range(n):
        acc = ti.math.vec3(0.0)
        for l in range(grad_points_levels.shape[0]):
            for d in ti.static(range(3)):
                acc[d] += grad_points_levels[l, i, d]
        for d in ti.static(range(3)):
            grad_points[i, d] = acc[d]
