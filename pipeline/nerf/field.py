"""The radiance field on the host: parameters, activation buffers and the forward and backward
passes, chaining the kernels in kernels/nerf/.

    points (n, 3) in [0,1]^3 -> hash encoding (n, L*F) -> density MLP -> h (n, 16)
        sigma = exp(h[:, 0])                                  (raw density, 1/length)
    [h, SH(dirs) (n, 16)] (n, 32) -> colour MLP -> sigmoid -> rgb (n, 3)

The colour network sees the density network's outputs and the view direction, so view-
dependent effects (highlights on glass) go into colour while density marks the surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels.nerf import activations as act
from kernels.nerf import hashgrid, level_weights, mlp, mlp_fused, mlp_shared
from kernels.nerf.device import on_cpu

GEO_FEATURES = 16
"""Outputs of the density network: the raw density and 15 features for the colour network."""
SH_COEFFS = 16


@dataclass
class FieldConfig:
    levels: int = 8
    """Hash-grid levels."""
    features: int = 2
    """Features per level."""
    log2_table: int = 16
    """log2 of the entries per level."""
    base_resolution: int = 16
    """Cells per side at the coarsest level."""
    max_resolution: int = 1024
    """Cells per side at the finest level."""
    hidden: int = 32
    """Width of the hidden layers."""
    aspect: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Each axis's share of a level's cells per side (box_aspect gives the box's extents over
    its longest, for cubic cells). (1, 1, 1): every axis gets the full count, so a flat box's
    cells are as flat as the box, and a tabletop's thin box spreads a level over many times the
    cells (and hash collisions) that its contents need."""

    def resolutions(self) -> np.ndarray:
        """Cells per side at each level and axis, (levels, 3) int32."""
        if self.levels == 1:
            per_level = [float(self.base_resolution)]
        else:
            growth = math.exp((math.log(self.max_resolution) - math.log(self.base_resolution)) / (self.levels - 1))
            per_level = [math.floor(self.base_resolution * growth ** l) for l in range(self.levels)]
        aspect = np.asarray(self.aspect, np.float64)
        return np.array([[max(1, round(r * a)) for a in aspect] for r in per_level], np.int32)


def box_aspect(box) -> tuple[float, float, float]:
    """FieldConfig.aspect for cubic cells in the box [[min], [max]]: each extent over the longest."""
    extent = np.asarray(box, np.float64)[1] - np.asarray(box, np.float64)[0]
    return tuple(float(e) for e in extent / extent.max())


PARAM_NAMES = ("table", "density_w1", "density_w2", "color_w1", "color_w2", "color_w3")


class NerfField:
    def __init__(self, cfg: FieldConfig, max_samples: int, dtype=ti.f32, seed: int = 0):
        self.cfg = cfg
        self.dtype = dtype
        self.max_samples = max_samples
        rng = np.random.default_rng(seed)
        enc = cfg.levels * cfg.features
        h = cfg.hidden
        shapes = {"table": (cfg.levels, 2 ** cfg.log2_table, cfg.features), "density_w1": (h, enc),
                  "density_w2": (GEO_FEATURES, h), "color_w1": (h, GEO_FEATURES + SH_COEFFS), "color_w2": (h, h),
                  "color_w3": (3, h)}
        self.params: dict[str, ti.Ndarray] = {}
        self.grads: dict[str, ti.Ndarray] = {}
        self.transposed: dict[str, ti.Ndarray] = {}
        """W^T of each layer (kernels/nerf/mlp.py's layouts): on a GPU the forward reads it
        (refreshed by every forward), on a CPU the input gradient (refreshed by the backward)."""
        self.major = mlp.input_major()
        self.fused = False
        """Both networks per sample in one kernel each way (kernels/nerf/mlp_fused.py) instead
        of layer by layer; the weight gradients are the same kernels either way."""
        self.shared = (ti.lang.impl.current_cfg().arch == ti.cuda and dtype == ti.f32
                       and mlp_shared.fits(enc, h, GEO_FEATURES + SH_COEFFS))
        """Both networks per sample with their weights in the block's shared memory
        (kernels/nerf/mlp_shared.py), the default on CUDA where the sizes fit: the forward keeps
        no activations, the backward evaluates the networks again and sums the weight gradients
        block by block (unless `fused`)."""
        self._dirs: ti.Ndarray | None = None
        """The directions of the latest forward, which the shared networks' backward reads again."""
        for name, shape in shapes.items():
            if name == "table":
                init = rng.uniform(-1e-4, 1e-4, shape)
            else:
                bound = math.sqrt(6.0 / (shape[0] + shape[1]))  # Xavier uniform
                init = rng.uniform(-bound, bound, shape)
            self.params[name] = self._array(shape, init)
            self.grads[name] = self._array(shape)
            if name != "table":
                self.transposed[name] = self._array(shape[::-1])
        self.level_weights: ti.Ndarray | None = None
        """Per-level scale of the encoding (coarse-to-fine training, set_level_weights), or None."""
        self.resolution = ti.ndarray(ti.i32, shape=(cfg.levels, 3))
        self.resolution.from_numpy(cfg.resolutions())
        # Entries in use per level: a level whose vertices fit is indexed densely.
        self.table_rows = ti.ndarray(ti.i32, shape=(cfg.levels,))
        self.table_rows.from_numpy(np.minimum(np.prod(cfg.resolutions().astype(np.int64) + 1, axis=1),
                                              2 ** cfg.log2_table).astype(np.int32))
        n = max_samples
        self.enc = self._array((n, enc))
        self.d_hidden = self._array((n, h))
        self.geo = self._array((n, GEO_FEATURES))
        self.color_in = self._array((n, GEO_FEATURES + SH_COEFFS))
        self.c_hidden1 = self._array((n, h))
        self.c_hidden2 = self._array((n, h))
        self.c_raw = self._array((n, 3))
        self.sigma = self._array((n,))
        self.rgb = self._array((n, 3))
        # gradient buffers
        self.g_raw3 = self._array((n, 3))
        self.g_h2 = self._array((n, h))
        self.g_h1 = self._array((n, h))
        self.g_color_in = self._array((n, GEO_FEATURES + SH_COEFFS))
        self.g_geo = self._array((n, GEO_FEATURES))
        self.g_dh = self._array((n, h))
        self.g_enc = self._array((n, enc))
        # Slices of samples the weight gradients sum in parallel: 64 keep 2 CPU cores busy; a GPU
        # wants thousands of threads (outputs x slices).
        self.chunks = 64 if on_cpu() else 1024
        # One layer's partial sums at a time on a CPU, all five layers' at once on a GPU.
        widest = max(enc, GEO_FEATURES + SH_COEFFS, h)
        weights = sum(int(np.prod(shape)) for name, shape in shapes.items() if name != "table")
        self.scratch = self._array(((max(h, GEO_FEATURES) * widest if on_cpu() else weights) * self.chunks,))
        if self.shared:  # each block's weight gradients, and their sums in PARTS groups
            self.partials = ti.ndarray(ti.f32, shape=(mlp_shared.blocks(n), weights))
            self.parts = ti.ndarray(ti.f32, shape=(mlp_shared.PARTS, weights))

    def _array(self, shape, values: np.ndarray | None = None) -> ti.Ndarray:
        a = ti.ndarray(self.dtype, shape=shape)
        if values is not None:
            a.from_numpy(np.asarray(values, dtype=np.float64 if self.dtype == ti.f64 else np.float32))
        else:
            a.fill(0)
        return a

    def set_level_weights(self, weights: np.ndarray | None) -> None:
        """Scale each level's features by weights[l] in every forward, sigma_only and backward
        from now on (None, or all ones: unscaled)."""
        if weights is None or np.all(np.asarray(weights) == 1.0):
            self.level_weights = None
            return
        if self.level_weights is None:
            self.level_weights = self._array((self.cfg.levels,))
        self.level_weights.from_numpy(np.asarray(weights, np.float64 if self.dtype == ti.f64 else np.float32))

    def _encode(self, points: ti.Ndarray, n: int) -> None:
        hashgrid.encode_forward(points, self.params["table"], self.resolution, self.enc, n)
        if self.level_weights is not None:
            level_weights.scale_levels(self.enc, self.level_weights, n, self.cfg.features)

    @property
    def n_params(self) -> int:
        return sum(int(np.prod(p.shape)) for p in self.params.values())

    def zero_grad(self) -> None:
        for g in self.grads.values():
            g.fill(0)

    def forward(self, points: ti.Ndarray, dirs: ti.Ndarray, n: int) -> tuple[ti.Ndarray, ti.Ndarray]:
        """sigma (n,) and rgb (n, 3) of n samples; keeps what the backward needs."""
        self._encode(points, n)
        self._dirs = dirs
        if self.shared and not self.fused:
            p = self.params
            mlp_shared.forward(self.enc, dirs, p["density_w1"], p["density_w2"], p["color_w1"], p["color_w2"],
                               p["color_w3"], self.sigma, self.rgb, n, self.enc.shape[1], self.cfg.hidden,
                               mlp_shared.BLOCK)
            return self.sigma, self.rgb
        return self._networks_forward(dirs, n)

    def _networks_forward(self, dirs: ti.Ndarray, n: int) -> tuple[ti.Ndarray, ti.Ndarray]:
        """Both networks on self.enc, layer by layer or per sample (fused), every activation kept."""
        if self.fused:
            p = self.params
            mlp_fused.forward(self.enc, dirs, p["density_w1"], p["density_w2"], p["color_w1"], p["color_w2"],
                              p["color_w3"], self.d_hidden, self.geo, self.color_in, self.c_hidden1, self.c_hidden2,
                              self.sigma, self.rgb, n, self.enc.shape[1], self.cfg.hidden)
            return self.sigma, self.rgb
        w = self._forward_weights(PARAM_NAMES[1:])
        mlp.linear_forward(self.enc, w["density_w1"], self.d_hidden, n, 1, self.major)
        mlp.linear_forward(self.d_hidden, w["density_w2"], self.geo, n, 0, self.major)
        act.density_and_color_input(self.geo, dirs, self.sigma, self.color_in, n)
        mlp.linear_forward(self.color_in, w["color_w1"], self.c_hidden1, n, 1, self.major)
        mlp.linear_forward(self.c_hidden1, w["color_w2"], self.c_hidden2, n, 1, self.major)
        mlp.linear_forward(self.c_hidden2, w["color_w3"], self.c_raw, n, 0, self.major)
        act.color_forward(self.c_raw, self.rgb, n)
        return self.sigma, self.rgb

    def sigma_only(self, points: ti.Ndarray, n: int) -> ti.Ndarray:
        """sigma (n,) without the colour network (occupancy updates, depth rendering)."""
        w = self._forward_weights(("density_w1", "density_w2"))
        self._encode(points, n)
        mlp.linear_forward(self.enc, w["density_w1"], self.d_hidden, n, 1, self.major)
        mlp.linear_forward(self.d_hidden, w["density_w2"], self.geo, n, 0, self.major)
        act.density_forward(self.geo, self.sigma, n)
        return self.sigma

    def _forward_weights(self, names) -> dict[str, ti.Ndarray]:
        """The matrices the forward reads: W^T of the current weights (input-major), or W."""
        if not self.major:
            return self.params
        self._refresh_transposed(names)
        return self.transposed

    def _refresh_transposed(self, names) -> None:
        """self.transposed[name] = W^T of the current weights, all `names` in one launch."""
        mlp.transpose_all([self.params[n] for n in names], [self.transposed[n] for n in names])

    def backward(self, points: ti.Ndarray, grad_sigma: ti.Ndarray, grad_rgb: ti.Ndarray, n: int,
                 density_clamp: float = 15.0, inputs_only: bool = False, grad_points: ti.Ndarray | None = None,
                 grad_points_levels: ti.Ndarray | None = None) -> None:
        """Accumulate d loss / d params into self.grads, after forward() on the same samples; with
        `inputs_only`, only the gradients at the networks' inputs (g_enc, g_color_in), for
        fitting cameras to a frozen field, and self.grads untouched. With `grad_points` (n, 3)
        and `grad_points_levels` (levels, n, 3, scratch) it also writes the gradient at the
        box-normalised sample positions (hashgrid.encode_backward)."""
        if self.shared and not self.fused:
            if not inputs_only:
                self._shared_backward(points, grad_sigma, grad_rgb, n, density_clamp, grad_points, grad_points_levels)
                return
            self._networks_forward(self._dirs, n)  # the activations the input gradients below read
        if self.fused:
            p = self.params
            mlp_fused.backward_inputs(self.rgb, grad_rgb, self.geo, grad_sigma, self.d_hidden, self.c_hidden1,
                                      self.c_hidden2, p["density_w1"], p["density_w2"], p["color_w1"], p["color_w2"],
                                      p["color_w3"], self.g_raw3, self.g_h2, self.g_h1, self.g_geo, self.g_dh,
                                      self.g_enc, n, density_clamp, self.enc.shape[1], self.cfg.hidden)
        else:
            if not self.major:  # the input gradients read W^T (the CPU's layout)
                self._refresh_transposed(PARAM_NAMES[1:])
            act.color_backward(self.rgb, grad_rgb, self.g_raw3, n)
            self._input_grad(self.g_raw3, "color_w3", self.g_h2, n, gate=self.c_hidden2)
            self._input_grad(self.g_h2, "color_w2", self.g_h1, n, gate=self.c_hidden1)
            self._input_grad(self.g_h1, "color_w1", self.g_color_in, n)
            # The colour network's input starts with the density network's 16 outputs.
            act.density_and_color_input_backward(self.geo, grad_sigma, self.g_color_in, self.g_geo, n, density_clamp)
            self._input_grad(self.g_geo, "density_w2", self.g_dh, n, gate=self.d_hidden)
            self._input_grad(self.g_dh, "density_w1", self.g_enc, n)
        if self.level_weights is not None:  # the encoding's gradient, which no weight gradient below reads
            level_weights.scale_levels(self.g_enc, self.level_weights, n, self.cfg.features)
        if inputs_only:
            return
        # Each layer's weight gradient from the gradient at its output and the input it read.
        chunks = max(1, min(self.chunks, n))
        layers = [(grad_y, x, self.grads[name]) for name, grad_y, x in (
            ("color_w3", self.g_raw3, self.c_hidden2), ("color_w2", self.g_h2, self.c_hidden1),
            ("color_w1", self.g_h1, self.color_in), ("density_w2", self.g_geo, self.d_hidden),
            ("density_w1", self.g_dh, self.enc))]
        if on_cpu():
            for grad_y, x, grad_w in layers:
                mlp.linear_backward_weight(grad_y, x, grad_w, self.scratch, n, chunks)
        else:  # a GPU: the five layers' tiles in one launch
            mlp.linear_backward_weights(layers, self.scratch, n, chunks)
        hashgrid.encode_backward(points, self.g_enc, self.resolution, self.grads["table"], n,
                                 table=self.params["table"], grad_points=grad_points,
                                 grad_points_levels=grad_points_levels)

    def _shared_backward(self, points, grad_sigma, grad_rgb, n, density_clamp, grad_points, grad_points_levels):
        """backward() through the shared-memory networks: g_enc and the weight gradients in one
        kernel (from this forward's encodings and directions), then the encoding's backward."""
        p, g = self.params, self.grads
        mlp_shared.backward(grad_rgb, grad_sigma, self.enc, self._dirs, p["density_w1"], p["density_w2"],
                            p["color_w1"], p["color_w2"], p["color_w3"], self.g_enc, self.partials, n, density_clamp,
                            self.enc.shape[1], self.cfg.hidden, mlp_shared.BLOCK)
        mlp_shared.reduce_partials(self.partials, self.parts, n, g["density_w1"], g["density_w2"], g["color_w1"],
                                   g["color_w2"], g["color_w3"])
        if self.level_weights is not None:
            level_weights.scale_levels(self.g_enc, self.level_weights, n, self.cfg.features)
        hashgrid.encode_backward(points, self.g_enc, self.resolution, self.grads["table"], n,
                                 table=self.params["table"], grad_points=grad_points,
                                 grad_points_levels=grad_points_levels)

    def _input_grad(self, grad_y: ti.Ndarray, name: str, grad_x: ti.Ndarray, n: int, gate=None) -> None:
        """grad_x = grad_y W (zeroed where `gate`, the ReLU output W read, is clamped)."""
        m = self.params[name] if self.major else self.transposed[name]  # refreshed by backward()
        mlp.linear_backward_input(grad_y, m, grad_x, n, gate, self.major)

    def state(self) -> dict[str, np.ndarray]:
        return {name: a.to_numpy() for name, a in self.params.items()}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        for name, a in self.params.items():
            a.from_numpy(np.asarray(state[name], dtype=a.to_numpy().dtype))

