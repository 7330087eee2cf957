"""The occupancy grid: a density estimate per cell, decayed and refreshed from the field, and
the bitfield the marcher reads. Cells (gx, gy, gz) cover the scene box, each axis with its own
count so that cells stay near-cubic in a flat box (a table top is 4x wider than it is tall).

A refresh (Instant-NGP's): every cell's estimate decays, then a chosen list of cells (all of them
early on; later a random share plus every occupied cell) is sampled at one random point each,
and each estimate becomes max(decayed estimate, sampled density).
"""

import taichi as ti

from kernels.launch import kernel


@ti.func
def cell_coords(c: ti.i32, gy: ti.i32, gz: ti.i32) -> ti.math.ivec3:
    """Flat index -> cell, in C order over (gx, gy, gz) as numpy's flatnonzero counts."""
    return ti.math.ivec3(c // (gy * gz), (c // gz) % gy, c % gz)


@kernel
def cell_points(cells: ti.types.ndarray(), offsets: ti.types.ndarray(), count: ti.i32, density: ti.types.ndarray(),
                points: ti.types.ndarray()):
    """points[i] = box-normalised position of cell cells[i] (flat index) at its random offset
    (in [0, 1)^3)."""
    gx, gy, gz = density.shape[0], density.shape[1], density.shape[2]
    for i in range(count):
        c = cell_coords(cells[i], gy, gz)
        points[i, 0] = (c[0] + offsets[i, 0]) / gx
        points[i, 1] = (c[1] + offsets[i, 1]) / gy
        points[i, 2] = (c[2] + offsets[i, 2]) / gz


@kernel
def decay(density: ti.types.ndarray(), factor: ti.f32):
    for I in ti.grouped(density):
        density[I] *= factor


@kernel
def splat_max(density: ti.types.ndarray(), cells: ti.types.ndarray(), sigma: ti.types.ndarray(), count: ti.i32):
    """density[cells[i]] = max(density[cells[i]], sigma[i]); a cell may appear twice in a list."""
    gy, gz = density.shape[1], density.shape[2]
    for i in range(count):
        c = cell_coords(cells[i], gy, gz)
        ti.atomic_max(density[c[0], c[1], c[2]], sigma[i])


@kernel
def binarize(density: ti.types.ndarray(), occupancy: ti.types.ndarray(), threshold: ti.f32) -> ti.i32:
    """occupancy = density > threshold; returns the number of occupied cells."""
    n = 0
    for I in ti.grouped(density):
        o = 1 if density[I] > threshold else 0
        occupancy[I] = ti.u8(o)
        n += o
    return n


@kernel
def grid_mean(density: ti.types.ndarray()) -> ti.f32:
    total = 0.0
    for I in ti.grouped(density):
        total += density[I]
    return total / (density.shape[0] * density.shape[1] * density.shape[2])
