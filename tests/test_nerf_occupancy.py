"""The occupancy refresh's choice of cells, made on the device: every cell while warming up;
after that every occupied cell and a random share of the rest, each at a random point inside
it, the draws repeatable and new for every refresh."""

import numpy as np
import pytest

ti = pytest.importorskip("taichi")


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu():
    ti.init(arch=ti.cpu, offline_cache=True, log_level=ti.WARN)
    yield


def choose(occ, first, chunk, every_cell, uniform, update, seed=0):
    from kernels.nerf import occupancy

    grid = ti.ndarray(ti.u8, shape=occ.shape)
    grid.from_numpy(occ.astype(np.uint8))
    counter = ti.ndarray(ti.i32, shape=(1,))
    cells = ti.ndarray(ti.i32, shape=(chunk,))
    points = ti.ndarray(ti.f32, shape=(chunk, 3))
    n = occupancy.choose_cells(grid, first, chunk, every_cell, uniform, seed, update, counter, cells, points)
    return cells.to_numpy()[:n], points.to_numpy()[:n]


def test_warming_up_samples_every_cell_once_at_a_point_inside_it():
    shape = (6, 5, 4)
    occ = np.zeros(shape, np.uint8)
    total = int(np.prod(shape))
    seen, pts = [], []
    for first in range(0, total, 50):  # in chunks, the last one short
        cells, points = choose(occ, first, 50, 1, 0.0, 1)
        seen.append(cells)
        pts.append(points)
    cells, points = np.concatenate(seen), np.concatenate(pts)
    assert np.array_equal(np.sort(cells), np.arange(total))
    coords = np.stack(np.unravel_index(cells, shape), 1)
    assert np.array_equal(np.floor(points * shape).astype(int), coords)  # each point in its own cell


def test_later_every_occupied_cell_and_a_share_of_the_rest():
    rng = np.random.default_rng(0)
    shape = (40, 30, 20)
    occ = (rng.uniform(size=shape) < 0.1).astype(np.uint8)
    total = int(np.prod(shape))
    occupied = np.flatnonzero(occ)
    cells, points = choose(occ, 0, total, 0, 0.125, 7)
    assert len(np.unique(cells)) == len(cells)
    assert np.isin(occupied, cells).all()
    others = np.setdiff1d(cells, occupied)
    assert len(others) == pytest.approx(0.125 * (total - len(occupied)), rel=0.05)
    again, points_again = choose(occ, 0, total, 0, 0.125, 7)
    order, order_again = np.argsort(cells), np.argsort(again)
    assert np.array_equal(cells[order], again[order_again])  # repeatable (the atomic order aside)
    assert np.array_equal(points[order], points_again[order_again])
    later, _ = choose(occ, 0, total, 0, 0.125, 8)
    assert len(np.intersect1d(np.setdiff1d(later, occupied), others)) < 0.25 * len(others)  # a new draw
    offsets = points * shape - np.stack(np.unravel_index(cells, shape), 1)
    assert np.histogram(offsets, 8, (0, 1))[0].min() > offsets.size / 8 * 0.9  # uniform in the cell


def test_on_the_cpu_the_chosen_cells_come_in_their_grid_order():
    """A CPU's refresh lists its cells in flat order, every run alike, so each cell's point
    takes the same place in the field's batch (and the same rounding) run after run."""
    rng = np.random.default_rng(3)
    occ = (rng.random((64, 64, 64)) < 0.3).astype(np.uint8)
    for _ in range(3):
        cells, _ = choose(occ, 0, 64 ** 3, 0, 0.2, 2)
        assert len(cells) > 80000 and np.array_equal(cells, np.sort(cells))

