"""The occupancy grid: a density estimate per cell, decayed and refreshed from the field, and
the bitfield the marcher reads. Cells (g, g, g) cover the scene box."""

import taichi as ti


@ti.kernel
def cell_points(offsets: ti.types.ndarray(), first: ti.i32, count: ti.i32, g: ti.i32, points: ti.types.ndarray()):
    """points[i] = box-normalised position of cell first + i, at its random offset (in [0, 1)^3)."""
    for i in range(count):
        c = first + i
        z = c // (g * g)
        y = (c // g) % g
        x = c % g
        points[i, 0] = (x + offsets[i, 0]) / g
        points[i, 1] = (y + offsets[i, 1]) / g
        points[i, 2] = (z + offsets[i, 2]) / g


@ti.kernel
def update_density(density: ti.types.ndarray(), sigma: ti.types.ndarray(), first: ti.i32, count: ti.i32,
                   g: ti.i32, decay: ti.f32):
    for i in range(count):
        c = first + i
        z = c // (g * g)
        y = (c // g) % g
        x = c % g
        density[x, y, z] = ti.max(density[x, y, z] * decay, sigma[i])


@ti.kernel
def binarize(density: ti.types.ndarray(), occupancy: ti.types.ndarray(), threshold: ti.f32) -> ti.i32:
    """occupancy = density > threshold; returns the number of occupied cells."""
    n = 0
    for I in ti.grouped(density):
        o = 1 if density[I] > threshold else 0
        occupancy[I] = ti.u8(o)
        n += o
    return n


@ti.kernel
def grid_mean(density: ti.types.ndarray()) -> ti.f32:
    total = 0.0
    for I in ti.grouped(density):
        total += density[I]
    return total / (density.shape[0] * density.shape[1] * density.shape[2])
