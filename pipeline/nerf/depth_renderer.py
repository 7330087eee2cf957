"""Depth maps of a trained NeRF for any pinhole camera, through kernels/nerf/depth.py.

Loads the density half of a model.npz (hash tables, density network, scene box, occupancy grid),
builds an occupancy grid for depth that keeps every cell where the density may exceed the
threshold m, and renders the vanilla, median and threshold z-depths of a camera in one pass.
Needs only numpy and taichi (the GPU machine has nothing else); call ti.init first.

Units: the model's sigma is per world unit. The threshold is given per metre, as the paper's
m = 15, and converted with the model's metres per unit: a field fitted in a box scaled by s sees
sigma / s, so m per unit = m per metre x metres per unit.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels.nerf import depth as kernels
from pipeline.cameras import Camera
from pipeline.nerf.field import FieldConfig

@dataclass
class DepthConfig:
    threshold: float = 15.0
    """m: the density per metre above which a sample is a surface (the paper's m = 15)."""
    step: float = 0.001
    """Marching step in metres (1 mm; at most 2 mm keeps depth in millimetres)."""
    refine: int = 6
    """Bisections of the bracket around the threshold crossing (a 1 mm step: 16 um, before the
    final step in log sigma)."""
    min_opacity: float = 0.5
    """Vanilla depth only where the ray's accumulated opacity reaches this; NaN elsewhere."""
    t_stop: float = 1e-4
    """Weights stop once the transmittance falls below this (the threshold search goes on)."""
    lattice: int = 2
    """Density samples per occupancy-cell edge when building the depth occupancy grid."""
    cull_fraction: float = 0.25
    """A cell is skipped only if its sampled density stays below this fraction of m (then the
    grid grows by one cell all round, for peaks between the samples)."""

    def check(self) -> None:
        if not (self.threshold > 0 and math.isfinite(self.threshold)):
            raise ValueError(f"threshold = {self.threshold}: m must be a positive density per metre")
        if not 0 < self.step <= 0.002:
            raise ValueError(f"step = {self.step} m: must be in (0, 0.002] (millimetre depth)")
        if not 0 <= self.refine <= 30:
            raise ValueError(f"refine = {self.refine}: expected 0 to 30 bisections")
        if not 0 < self.min_opacity <= 1:
            raise ValueError(f"min_opacity = {self.min_opacity}: expected a value in (0, 1]")
        if self.lattice < 1:
            raise ValueError(f"lattice = {self.lattice}: at least 1 sample per cell edge")
        if not 0 < self.cull_fraction <= 1:
            raise ValueError(f"cull_fraction = {self.cull_fraction}: expected a value in (0, 1]")


class ModelError(ValueError):
    """A model.npz that cannot be rendered."""


@dataclass
class DensityModel:
    """The density half of a trained field (numpy arrays), as model.npz stores it."""

    field: FieldConfig
    table: np.ndarray
    density_w1: np.ndarray
    density_w2: np.ndarray
    box: np.ndarray
    """(2, 3) world units."""
    occupancy: np.ndarray | None
    """The training's occupancy bitfield (gx, gy, gz), or None."""
    density_grid: np.ndarray | None
    """The training's density estimate per occupancy cell (per world unit), or None."""
    metres_per_unit: float = 1.0

    @staticmethod
    def from_state(state) -> "DensityModel":
        """From model.npz's arrays (an np.load result or the trainer's state dict)."""
        required = ("config", "box", "field/table", "field/density_w1", "field/density_w2")
        missing = [k for k in required if k not in state]
        if missing:
            raise ModelError(f"not a NeRF model: no {', '.join(missing)}")
        config = json.loads(str(state["config"]))
        fc = FieldConfig(**config["field"])
        table = np.asarray(state["field/table"], np.float32)
        w1 = np.asarray(state["field/density_w1"], np.float32)
        w2 = np.asarray(state["field/density_w2"], np.float32)
        box = np.asarray(state["box"], np.float64)
        if table.shape != (fc.levels, 2 ** fc.log2_table, fc.features):
            raise ModelError(f"hash table of shape {table.shape} does not match its config {config['field']}")
        if w1.shape != (fc.hidden, fc.levels * fc.features) or w2.shape[1] != fc.hidden:
            raise ModelError(f"density network of shapes {w1.shape}, {w2.shape} does not match its config")
        if box.shape != (2, 3) or np.any(box[1] <= box[0]):
            raise ModelError(f"scene box {box.tolist()} is not a box")
        for name, a in (("table", table), ("density_w1", w1), ("density_w2", w2)):
            if not np.all(np.isfinite(a)):
                raise ModelError(f"{name} holds NaN or Inf")
        occ = np.asarray(state["occupancy"]) if "occupancy" in state else None
        grid = np.asarray(state["density_grid"], np.float32) if "density_grid" in state else None
        for name, g in (("occupancy", occ), ("density_grid", grid)):
            if g is not None and g.ndim != 3:
                raise ModelError(f"{name} has shape {g.shape}; expected a 3D grid over the box")
        if occ is not None and grid is not None and occ.shape != grid.shape:
            raise ModelError(f"occupancy {occ.shape} and density_grid {grid.shape} differ in shape")
        return DensityModel(fc, table, w1, w2, box, occ, grid, float(config.get("metres_per_unit", 1.0)))

    @staticmethod
    def load(path) -> "DensityModel":
        with np.load(path) as state:
            return DensityModel.from_state(state)


def _nd(values: np.ndarray, dtype=ti.f32) -> ti.Ndarray:
    a = ti.ndarray(dtype, shape=values.shape)
    a.from_numpy(values)
    return a


class DepthRenderer:
    def __init__(self, model: DensityModel, cfg: DepthConfig, cell: float = 0.006):
        """`cell`: edge of a depth occupancy cell in metres when the model brings no grid
        (otherwise the training grid's cells, so the two can be merged)."""
        cfg.check()
        self.model, self.cfg = model, cfg
        fc = model.field
        self.features, self.hidden = fc.features, fc.hidden
        self.table = _nd(model.table)
        self.w1 = _nd(model.density_w1)
        self.w2 = _nd(np.ascontiguousarray(model.density_w2[:1]))
        self.resolution = _nd(fc.resolutions().astype(np.int32), ti.i32)
        self.box_min = ti.math.vec3(*model.box[0])
        self.box_max = ti.math.vec3(*model.box[1])
        self.log_threshold = math.log(cfg.threshold * model.metres_per_unit)
        self.step = cfg.step / model.metres_per_unit
        known = model.density_grid if model.density_grid is not None else model.occupancy
        if known is not None:
            dims = known.shape
        else:
            cell /= model.metres_per_unit
            dims = tuple(int(np.clip(math.ceil(e / cell), 1, 512)) for e in model.box[1] - model.box[0])
        grid = self.occupancy_grid(dims)
        self.occupied_fraction = float(grid.mean())
        self.occupancy = _nd(grid.astype(np.uint8), ti.u8)
        self._out: dict[int, ti.Ndarray] = {}

    def occupancy_grid(self, dims: tuple[int, int, int]) -> np.ndarray:
        """(gx, gy, gz) bool, the cells to march through: every cell training marched through,
        and every cell whose density estimate (training's, or else a lattice of `lattice`
        samples per cell edge, grown by one cell for peaks between the samples) exceeds
        cull_fraction x m. So a cell whose density exceeds m is never skipped, whatever the
        threshold training culled at."""
        floor = self.cfg.threshold * self.model.metres_per_unit * self.cfg.cull_fraction
        if self.model.density_grid is not None:
            grid = self.model.density_grid > floor
        else:
            grid = dilate(self.lattice_max(dims) > math.log(floor))
        if self.model.occupancy is not None:
            grid |= self.model.occupancy > 0
        return grid

    def lattice_max(self, dims: tuple[int, int, int]) -> np.ndarray:
        """(gx, gy, gz): the largest log density of each cell's (s + 1)^3 lattice points."""
        s = self.cfg.lattice
        lattice = ti.ndarray(ti.f32, shape=tuple(s * g + 1 for g in dims))
        kernels.lattice_density(self.table, self.resolution, self.w1, self.w2, lattice, self.features, self.hidden)
        raw = lattice.to_numpy()
        for axis, g in enumerate(dims):
            raw = np.max([np.take(raw, np.arange(o, o + s * g, s), axis=axis) for o in range(s + 1)], axis=0)
        return raw

    def render(self, camera: Camera, threshold_only: bool = False) -> dict[str, np.ndarray]:
        """{'vanilla', 'median', 'threshold': (h, w) float32 z-depth in metres (NaN: none),
        'opacity': (h, w)} for a camera (its pose in world units). With `threshold_only`, just
        {'threshold'}: each ray stops at its first crossing of m instead of marching on until
        it is opaque."""
        n = camera.width * camera.height
        out = self._out.get(n)
        if out is None:
            out = self._out[n] = ti.ndarray(ti.f32, shape=(4, n))
        self.launch(camera, out, threshold_only)
        if threshold_only:
            return {"threshold": (out.to_numpy()[2] * self.model.metres_per_unit).reshape(camera.height, camera.width)}
        res = out.to_numpy().reshape(4, camera.height, camera.width)
        res[:3] *= self.model.metres_per_unit
        return {"vanilla": res[0], "median": res[1], "threshold": res[2], "opacity": res[3]}

    def launch(self, camera: Camera, out: ti.Ndarray, threshold_only: bool = False) -> None:
        """The kernel alone, results left on the device (for timing)."""
        c = self.cfg
        kernels.render_depth(np.asarray(camera.c2w, np.float32), camera.fx, camera.fy, camera.cx, camera.cy,
                             camera.width, camera.height, self.box_min, self.box_max, self.occupancy, self.table,
                             self.resolution, self.w1, self.w2, self.step, self.log_threshold, c.refine,
                             c.min_opacity, c.t_stop, out, self.features, self.hidden, not threshold_only)


def dilate(grid: np.ndarray) -> np.ndarray:
    """A boolean grid grown by one cell along each axis and diagonal (3 x 3 x 3)."""
    out = grid.copy()
    for axis in range(3):
        g = out.copy()
        lead = [slice(None)] * 3
        lag = [slice(None)] * 3
        lead[axis], lag[axis] = slice(1, None), slice(None, -1)
        g[tuple(lag)] |= out[tuple(lead)]
        g[tuple(lead)] |= out[tuple(lag)]
        out = g
    return out
