"""The occupancy grid: a density estimate per cell, decayed and refreshed from the field, and
the bitfield the marcher reads. Cells (gx, gy, gz) cover the scene box, each axis with its own
count so that cells stay near-cubic in a flat box (a table top is 4x wider than it is tall).

A refresh (Instant-NGP's): every cell's estimate decays, then chosen cells (all of them early on;
later a random share plus every occupied cell) are sampled at one random point each, and each
estimate becomes max(decayed estimate, sampled density). The cells are chosen and their points
drawn on the device (choose_cells), chunk by chunk of the grid.
"""

import taichi as ti

from kernels.launch import kernel
from kernels.nerf.device import on_cpu
from kernels.nerf.rays import hash_uniform


@ti.func
def cell_coords(c: ti.i32, gy: ti.i32, gz: ti.i32) -> ti.math.ivec3:
    """Flat index -> cell, in C order over (gx, gy, gz) as numpy's flatnonzero counts."""
    return ti.math.ivec3(c // (gy * gz), (c // gz) % gy, c % gz)


def choose_cells(occupancy, first: int, chunk: int, every_cell: int, uniform: float, seed: int, update: int,
                 counter, cells, points) -> int:
    """The cells of flat indices first .. first + chunk - 1 that a refresh samples: all of them
    (`every_cell`), else every occupied one and each other with probability `uniform`. Each
    chosen cell's flat index goes to cells[k] and a random box-normalised point in it to
    points[k], k counted by an atomic add on counter[0] (a one-element array); returns how many.
    The draws are hashes of (seed, update, cell): nothing is uploaded, and a cell's point is the
    same on every device. On a CPU the cells go in order (k follows the flat index), so the
    field evaluates each cell's point in the same place of its batch every run."""
    return _choose_cells(occupancy, first, chunk, every_cell, uniform, seed, update, counter, cells, points, on_cpu())


@kernel
def _choose_cells(occupancy: ti.types.ndarray(), first: ti.i32, chunk: ti.i32, every_cell: ti.i32, uniform: ti.f32,
                  seed: ti.u32, update: ti.u32, counter: ti.types.ndarray(), cells: ti.types.ndarray(),
                  points: ti.types.ndarray(), serial: ti.template()) -> ti.i32:
    gx, gy, gz = occupancy.shape[0], occupancy.shape[1], occupancy.shape[2]
    counter[0] = 0  # a top-level statement: runs before the loop
    ti.loop_config(serialize=serial)
    for i in range(chunk):
        c = first + i
        if c < gx * gy * gz:
            at = cell_coords(c, gy, gz)
            cu = ti.u32(c)
            if every_cell != 0 or occupancy[at[0], at[1], at[2]] != 0 or \
                    hash_uniform(seed ^ ti.u32(0x68E31DA4), update, cu) < uniform:
                k = ti.atomic_add(counter[0], 1)
                cells[k] = c
                points[k, 0] = (at[0] + hash_uniform(seed ^ ti.u32(0xB5297A4D), update, cu)) / gx
                points[k, 1] = (at[1] + hash_uniform(seed ^ ti.u32(0x1B56C4E9), update, cu)) / gy
                points[k, 2] = (at[2] + hash_uniform(seed ^ ti.u32(0x7FEB352D), update, cu)) / gz
    return counter[0]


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


def grid_mean(density) -> float:
    """The mean density of the grid: a parallel sum on a GPU; on a CPU the cells in order, so
    the sum (and a seeded training) comes out the same every run."""
    return _grid_mean(density, on_cpu())


@kernel
def _grid_mean(density: ti.types.ndarray(), serial: ti.template()) -> ti.f32:
    total = 0.0
    ti.loop_config(serialize=serial)
    for I in ti.grouped(density):
        total += density[I]
    return total / (density.shape[0] * density.shape[1] * density.shape[2])
