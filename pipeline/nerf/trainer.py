"""NeRF training on the host: data on the device, one training step, occupancy updates and
rendering of whole views, all through the kernels in kernels/nerf/.

World units are the dataset's (metres for our scenes): sigma is per metre and the occupancy
threshold is stated per metre too, below the depth stage's m so glass is never culled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from kernels.nerf import (adam, capped_distortion, capped_distortion_pieces, envmap, gradient_scaling, hashgrid,
                          march, occupancy, opacity_prior, pose_gradient, rays, render, sh, view_ramp)
from kernels.nerf.device import on_cpu
from pipeline.cameras import pixel_directions
from pipeline.nerf.field import GEO_FEATURES, FieldConfig, NerfField
from pipeline.nerf.pose_corrections import PoseCorrections


MAX_PIXELS = 2 ** 31 - 1
"""Training pixels a capture may hold: the device's pixel order indexes them in 32 bits."""

MIN_CAPACITY = 1 << 15
"""Fewest samples the buffers hold, whatever the step's target: occupancy updates and renders
go through them in chunks of this size, and chunks of a few thousand samples (2048 a step)
made those passes thousands of launches (minutes on the dev VM, more than a minute on an H200)."""

HOLD_FRAME_EVERY = 10
"""With hold_pose_frame, how often (steps) the corrections' common similarity is taken out: a
round trip of the corrections to the host, negligible on the CPU, and drift over ten steps is
far below what it corrects."""


@dataclass
class TrainConfig:
    iterations: int = 5000
    target_samples: int = 16384
    """Samples per step; the number of rays adapts to keep it (the train stage's CPU default;
    on CUDA it takes 2^18)."""
    max_rays: int = 8192
    lr: float = 1e-2
    step_size: float = 0.0015
    """Marching step, world units (1.5 mm)."""
    occupancy_cell: float = 0.006
    """Edge of an occupancy cell, world units; each axis of the box gets as many cells as fit
    (at most 512)."""
    occupancy_every: int = 16
    occupancy_warmup: int = 64
    occupancy_decay: float = 0.95
    occupancy_uniform: float = 0.125
    """Chance of each empty cell being sampled in a refresh after warm-up (every occupied cell is)."""
    occupancy_threshold: float = 5.0
    """A cell is occupied when its density exceeds this (per world unit); keep it below m."""
    occupancy_rewarm: float = 0.2
    """Every this fraction of the training, every cell is marched again for `occupancy_warmup`
    steps, as at the start, so that a thin wall whose density once fell under the threshold (a
    culled cell gets no gradient) can grow back where the images want it (0: culled for good).
    No rewarm starts closer to the end than twice occupancy_warmup."""
    env_height: int = 16
    env_width: int = 32
    t_stop: float = 1e-4
    shuffle: bool = True
    """Draw pixels without replacement, epoch by epoch, instead of independently each step."""
    density_clamp: float = 15.0
    distortion: float = 0.05
    """Weight of Mip-NeRF 360's distortion loss (kernels/nerf/render.py), which gathers each
    ray's weight into one place: a haze of low density around glass becomes empty space."""
    distortion_cap: float = 0.03
    """Longest distance (world units) the distortion loss charges a pair of samples for
    (kernels/nerf/capped_distortion.py): a tall glass pays for the table behind it no more than
    a small object's haze pays for the table under it (0: no cap, Mip-NeRF 360's)."""
    distortion_ramp: float = 0.5
    """Fraction of the training over which the distortion weight rises linearly from 0 to
    `distortion` (0: the full weight from the first step)."""
    opacity_prior: float = 0.0
    """Weight of the sparsity prior on the samples' opacity (kernels/nerf/opacity_prior.py): a
    haze that only some views' pixels pay for costs what it covers (0: off). At 0.001-0.003 it
    took the skirts round the glass away but thinned the glass and the table's dark squares
    (benchmarks/history/training.md, "What the false surfaces on glass are made of")."""
    near_plane: float = 0.5
    """A near plane for every training camera, as a fraction of the cameras' median distance to the
    box's centre: a ray's samples start that far from its camera, so that no view can paint the
    space just in front of it, which the other views cross at a distance (0: from the camera).
    Held-out views are rendered with the same near plane; `near_gradient` then measures its
    distances from the near plane, where the samples start."""
    near_gradient: float = 0.0
    """Near-camera gradient scaling (kernels/nerf/gradient_scaling.py): samples nearer their camera
    than this fraction of the cameras' median distance to the box's centre have their gradients
    scaled by the square of their distance over it (0: off)."""
    level_ramp: float = 0.0
    """Fraction of the training over which the hash grid's finer levels fade in, one after
    another (kernels/nerf/level_weights.py; 0: all levels from the start)."""
    opaque_floor: bool = True
    """Rays that leave the box through its floor see black, not the environment map: the floor
    of a tabletop capture's box lies in or under the table, which nothing is seen through."""
    view_ramp: float = 0.0
    """Fraction of the training over which the colour network's view directions grow from 0 to
    their full length (kernels/nerf/view_ramp.py): view-independent colour first (0: off)."""
    refine_poses: bool = False
    """Refine every training view's pose with the field: a rigid correction per view (a turn
    about a point on its optical axis, `pose_pivot`, and a move), learned by Adam from the gradients at its rays'
    samples and view directions (kernels/nerf/pose_gradient.py; `refined_c2w` gives the poses)."""
    pose_lr: float = 1e-4
    """Adam's learning rate for the pose corrections (radians and world units), decayed as the
    field's (the train stage's default; at 1e-3 they wandered off)."""
    pose_delay: float = 0.1
    """Fraction of the training for which the pose corrections are held still, while the field
    takes form; their learning rate then rises linearly over as many steps again (0: they learn
    from the first step). A field of a few hundred steps is a fog, and poses that learn from it
    wander off and are built into the field."""
    pose_pivot: float = 0.0
    """Where a view's correction turns its camera: about the point on its optical axis this
    fraction of its distance to the box's centre in front of it (0: about its own centre; 1: at
    the scene's depth, where a turn orbits the scene and a move shifts the image)."""
    hold_pose_frame: bool = True
    """With refine_poses, keep the refined cameras in the given cameras' frame: every
    HOLD_FRAME_EVERY steps the similarity between the given and corrected cameras (the turn from
    their orientations, scale and shift from their centres) is taken out of the corrections
    (PoseCorrections.hold_frame)."""
    refine_focal: bool = False
    """With refine_poses, refine one focal-length scale all training views share as well (at
    focal_lr, in log scale): for a camera whose focal length is only guessed. With the frame free
    (hold_pose_frame off), each camera moves back along its axis by its distance to the box's
    centre times the scale's growth (a dolly zoom, PoseCorrections' `dolly`): a longer focal
    length alone would magnify the scene, which a field growing on the guess builds in faster
    than the focal length comes back. A held frame would take that common move back out, so
    there the focal length changes alone (it then corrects a field already grown right)."""
    focal_lr: float = 1e-3
    """Adam's learning rate for the focal correction (log scale a step), decayed as pose_lr."""
    l2: float = 1e-6
    seed: int = 0


@dataclass
class Views:
    """Images (n, h, w, 3) float32 in [0, 1], camera-to-world (n, 4, 4), intrinsics (n, 4), and
    for cut-out images (RGBA, as Blender's NeRF datasets) their alpha (n, h, w) in [0, 1]."""

    images: np.ndarray
    c2w: np.ndarray
    intrinsics: np.ndarray
    alpha: np.ndarray | None = None


def _nd(values: np.ndarray, dtype=ti.f32) -> ti.Ndarray:
    a = ti.ndarray(dtype, shape=values.shape)
    a.from_numpy(values.astype(np.float32 if dtype == ti.f32 else (np.int32 if dtype == ti.i32 else np.uint8)))
    return a


class Trainer:
    def __init__(self, field_cfg: FieldConfig, cfg: TrainConfig, train: Views, box: np.ndarray):
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.box = np.asarray(box, np.float64)
        self.box_min = ti.math.vec3(*self.box[0])
        self.box_max = ti.math.vec3(*self.box[1])
        self.capacity = max(cfg.target_samples * 2, MIN_CAPACITY)
        self.field = NerfField(field_cfg, self.capacity, ti.f32, cfg.seed)
        self.env = _nd(np.full((cfg.env_height, cfg.env_width, 3), 0.5, np.float32))
        self.env_grad = _nd(np.zeros((cfg.env_height, cfg.env_width, 3), np.float32))
        self.params = dict(self.field.params, env=self.env) if train.alpha is None else dict(self.field.params)
        self.grads = {name: self.env_grad if name == "env" else self.field.grads[name] for name in self.params}
        self.moments = {k: (_nd(np.zeros(p.shape, np.float32)), _nd(np.zeros(p.shape, np.float32)))
                        for k, p in self.params.items()}
        # The networks' weights (with weight decay) take one Adam launch together: their
        # parameters, gradients and moments as adam.adam_matrices takes them.
        weights = [k for k in self.params if k not in ("table", "env")]
        self._weight_arrays = ([self.params[k] for k in weights], [self.grads[k] for k in weights],
                               [self.moments[k][0] for k in weights], [self.moments[k][1] for k in weights])
        self.train = train
        # 8-bit images (the codes k/255, as PNGs give) stay on the device as bytes: a quarter of
        # the memory of floats, which counts for large captures.
        codes = np.round(train.images * 255.0)
        if np.all(np.abs(codes / 255.0 - train.images) < 1e-6):
            self.images, self.image_scale = _nd(codes, ti.u8), 1.0 / 255.0
        else:
            self.images, self.image_scale = _nd(train.images), 1.0
        del codes
        # Cut-out images have no background to learn: each ray gets a random background colour,
        # composited under its target too, so the field cannot paint geometry into the
        # background. Photographs (no alpha) learn the environment map instead.
        self.alpha = _nd(train.alpha) if train.alpha is not None else None
        self.c2w = _nd(train.c2w)
        self.intrinsics = _nd(train.intrinsics)
        self.poses: PoseCorrections | None = None
        """The training views' learned camera corrections (refine_poses), whose c2w and
        intrinsics the rays then come from."""
        if cfg.refine_focal and not cfg.refine_poses:
            raise ValueError("refine_focal needs refine_poses: the focal correction learns with the poses")
        if cfg.refine_poses:
            if cfg.view_ramp > 0:
                raise ValueError("refine_poses with view_ramp: the view directions' gradient assumes unscaled directions")
            c2w = np.asarray(train.c2w)
            offset = c2w[:, :3, 3] - self.box.mean(axis=0)
            distance = np.linalg.norm(offset, axis=1)
            # The scene's depth in front of each camera; no dolly with a held frame, which would
            # take its common move back out.
            dolly = None if cfg.hold_pose_frame else np.maximum(np.einsum("ni,ni->n", offset, c2w[:, :3, 2]), 0.0)
            self.poses = PoseCorrections(train.c2w, train.intrinsics, cfg.refine_focal, cfg.pose_pivot * distance,
                                         dolly)
            self.inv_extent = ti.math.vec3(*(1.0 / (self.box[1] - self.box[0])))
        self.n_pixels = train.images.shape[1] * train.images.shape[2]
        dims = tuple(int(np.clip(math.ceil(e / cfg.occupancy_cell), 1, 512)) for e in self.box[1] - self.box[0])
        self.density_grid = _nd(np.zeros(dims, np.float32))
        self.occupancy = ti.ndarray(ti.u8, shape=dims)
        self.occupancy.fill(1)
        self.cell_list = ti.ndarray(ti.i32, shape=(self.capacity,))
        self._occupancy_updates = 0
        self._rewarming = False
        self._rewarm_every = round(cfg.occupancy_rewarm * cfg.iterations)
        """Steps between rewarms of the occupancy grid (0: none)."""
        self.occupied_fraction = 1.0
        self.max_per_ray = int(math.ceil(np.linalg.norm(self.box[1] - self.box[0]) / cfg.step_size)) + 1
        self.n_rays = min(cfg.max_rays, 1024)
        r = cfg.max_rays
        self._ray_buffers(r)
        s = self.capacity
        self.points = _nd(np.zeros((s, 3), np.float32))
        self.sdirs = _nd(np.zeros((s, 3), np.float32))
        self.delta = _nd(np.zeros(s, np.float32))
        self.ts = _nd(np.zeros(s, np.float32))
        self.g_sigma = _nd(np.zeros(s, np.float32))
        self.g_rgb = _nd(np.zeros((s, 3), np.float32))
        if self.poses is not None:
            self.g_unit = _nd(np.zeros((s, 3), np.float32))
            # Scratch for the CPU's per-level encoding backward: each level's share of g_unit.
            self.g_unit_levels = ti.ndarray(ti.f32, shape=(field_cfg.levels, s, 3)) if on_cpu() else None
            self.g_dirs = _nd(np.zeros((s, 3), np.float32))
            self.ray_view = ti.ndarray(ti.i32, shape=(cfg.max_rays,))
        camera_distance = float(np.median(np.linalg.norm(train.c2w[:, :3, 3] - self.box.mean(axis=0), axis=1)))
        self.near_distance = cfg.near_gradient * camera_distance
        """World distance within which gradients are scaled down (0: none)."""
        self.near_plane = cfg.near_plane * camera_distance
        """World distance from its camera at which a ray's samples start."""
        self.step_count = 0
        self._last_distortion = 0.0
        self._capped_buffers = None
        """The capped distortion loss's per-sample weights and gradients, made at its first step."""
        self._capped_sums = None
        """On a GPU, the capped distortion loss's per-piece and per-ray sums
        (capped_distortion_pieces), made at its first step."""
        self._distortion_on_card: tuple[int, float] | None = None
        """(rays, weight) of the latest step's capped distortion loss while its sums are on the
        card (a GPU), summed when last_distortion is read."""
        total = train.images.shape[0] * self.n_pixels
        if total > MAX_PIXELS:
            raise OverflowError(f"{total} training pixels: more than a 32-bit index holds")
        self.order = ti.ndarray(ti.i32, shape=(max(total, cfg.max_rays),))
        self._cursor = self.order.shape[0]  # used up: the first step draws the first epoch
        self.sample_total = ti.ndarray(ti.i32, shape=(1,))

    def _ray_buffers(self, r: int) -> None:
        self.origins = _nd(np.zeros((r, 3), np.float32))
        self.dirs = _nd(np.zeros((r, 3), np.float32))
        self.target = _nd(np.zeros((r, 3), np.float32))
        self.jitter = _nd(np.zeros(r, np.float32))
        self.counts = ti.ndarray(ti.i32, shape=(r,))
        self.starts = ti.ndarray(ti.i32, shape=(r,))
        self.segment_offsets = ti.ndarray(ti.i32, shape=(r, march.SEGMENTS))
        self.bg = _nd(np.zeros((r, 3), np.float32))
        self.out_rgb = _nd(np.zeros((r, 3), np.float32))
        self.out_depth = _nd(np.zeros(r, np.float32))
        self.out_opacity = _nd(np.zeros(r, np.float32))
        self.ray_loss = _nd(np.zeros(r, np.float32))
        self.g_bg = _nd(np.zeros((r, 3), np.float32))
        self.ray_pieces = _nd(np.zeros((r, render.PIECES + 2, 4), np.float32))

    @property
    def last_distortion(self) -> float:
        """The distortion term of the latest step that had one (weighted), for logging; on a GPU
        reading it waits for the card."""
        if self._distortion_on_card is not None:
            n_rays, weight = self._distortion_on_card
            self._last_distortion = capped_distortion_pieces.loss(self._capped_sums, n_rays, weight)
            self._distortion_on_card = None
        return self._last_distortion

    @last_distortion.setter
    def last_distortion(self, value: float) -> None:
        self._last_distortion = value
        self._distortion_on_card = None

    # -- training ---------------------------------------------------------------------------

    def lr_at(self, it: int) -> float:
        frac = it / max(self.cfg.iterations, 1)
        return self.cfg.lr * (1.0 if frac < 0.6 else 0.33 if frac < 0.85 else 0.1)

    def _progress(self, it: int, fraction: float) -> float:
        """How far step `it` is into a ramp over the first `fraction` of the training, 0 to 1
        (1 throughout for a fraction of 0: no ramp)."""
        if fraction <= 0:
            return 1.0
        return min(1.0, it / (fraction * max(self.cfg.iterations, 1)))

    def _ramp_levels(self, it: int) -> None:
        """BARF's weights: level l fully on once alpha = 1 + (L - 1) progress passes l + 1, fading
        in by a raised cosine over the step before; the coarsest level always on."""
        levels = self.field.cfg.levels
        progress = self._progress(it, self.cfg.level_ramp)
        if progress >= 1.0:
            if self.field.level_weights is not None:
                self.field.set_level_weights(None)
            return
        alpha = 1.0 + (levels - 1) * progress
        x = np.clip(alpha - np.arange(levels), 0.0, 1.0)
        self.field.set_level_weights(0.5 * (1.0 - np.cos(np.pi * x)))

    def distortion_at(self, it: int) -> float:
        """The distortion loss's weight at step `it`."""
        return self.cfg.distortion * self._progress(it, self.cfg.distortion_ramp)

    def step(self, want_loss: bool = True) -> tuple[float, int]:
        """One training step on random pixels of random training images; (loss, samples). The
        loss costs a copy from the device, so a caller that logs it now and then asks for it
        only then (`want_loss`; NaN otherwise); a loss that is not finite raises when read."""
        cfg = self.cfg
        self.step_count += 1
        it = self.step_count
        n_rays = self.n_rays
        if cfg.level_ramp > 0:
            self._ramp_levels(it)
        first = self._next_pixels(n_rays)
        c2w, intrinsics = self.c2w, self.intrinsics
        if self.poses is not None:
            self.poses.apply()
            c2w, intrinsics = self.poses.c2w, self.poses.intrinsics
        rays.pixel_rays(self.images, self.image_scale, c2w, intrinsics, self.order, first, self.origins,
                        self.dirs, self.target, self.jitter, cfg.seed, it, n_rays, self.near_plane)
        n_samples = self._march(n_rays)
        view_scale = self._progress(it, cfg.view_ramp)
        if view_scale < 1.0:
            view_ramp.scale_directions(self.sdirs, n_samples, view_scale)
        f = self.field
        sigma, rgb = f.forward(self.points, self.sdirs, n_samples)
        if self.alpha is None:
            envmap.env_forward(self.dirs, self.env, self.bg, n_rays)
            if cfg.opaque_floor:
                envmap.zero_floor_rays(self.origins, self.dirs, self.box_min, self.box_max, self.bg, n_rays)
        else:
            rays.composite_target(self.alpha, self.order, first, self.bg, self.target, cfg.seed, it, n_rays)
        if on_cpu():  # a thread a ray; a GPU wants more threads than a step has rays
            render.composite_train(sigma, rgb, self.delta, self.starts, self.counts, self.bg, self.target,
                                   self.g_sigma, self.g_rgb, self.g_bg, self.ray_loss, n_rays, cfg.t_stop)
        else:
            render.composite_train_pieces(sigma, rgb, self.delta, self.starts, self.counts, self.bg, self.target,
                                          self.g_sigma, self.g_rgb, self.g_bg, self.ray_loss, self.ray_pieces, n_rays,
                                          cfg.t_stop)
        loss = math.nan
        if want_loss:
            loss = float(self.ray_loss.to_numpy()[:n_rays].sum(dtype=np.float64))
            if not math.isfinite(loss):
                raise FloatingPointError(f"the loss is {loss} at step {it}")
        weight = self.distortion_at(it)
        if weight > 0 and cfg.distortion_cap > 0:
            if self._capped_buffers is None:
                self._capped_buffers = (ti.ndarray(ti.f32, shape=self.capacity), ti.ndarray(ti.f32, shape=self.capacity))
                if not on_cpu():
                    self._capped_sums = _nd(np.zeros((cfg.max_rays, render.PIECES + 1, 2), np.float32))
            if on_cpu():
                self.last_distortion = capped_distortion.capped_distortion_backward(
                    sigma, self.delta, self.ts, self.starts, self.counts, self.g_sigma, *self._capped_buffers, n_rays,
                    cfg.t_stop, weight, cfg.distortion_cap)
            else:  # a ray's work over many threads, after composite_train_pieces; no wait for the loss
                capped_distortion_pieces.capped_distortion_backward_pieces(
                    sigma, self.delta, self.ts, self.starts, self.counts, self.ray_pieces, self.g_sigma,
                    *self._capped_buffers, self._capped_sums, n_rays, weight, cfg.distortion_cap)
                self._distortion_on_card = (n_rays, weight)
        elif weight > 0:
            self.last_distortion = render.distortion_backward(sigma, self.delta, self.ts, self.starts, self.counts,
                                                              self.g_sigma, n_rays, cfg.t_stop, weight)
        if cfg.opacity_prior > 0:
            opacity_prior.opacity_prior_backward(sigma, self.delta, self.starts, self.counts, self.g_sigma, n_rays,
                                                 cfg.t_stop, cfg.opacity_prior)
        if self.near_distance > 0:
            gradient_scaling.scale_near_camera(self.ts, self.g_sigma, self.g_rgb, n_samples, self.near_distance)
        # The gradients are zero here: they start so, and each Adam step zeroes them. A step that
        # moves the cameras has the samples' own gradient made in the same pass.
        ramp = self._progress(it, 2 * cfg.pose_delay) if self.poses is not None else 0.0
        moves_cameras = ramp > 0.5
        f.backward(self.points, self.g_sigma, self.g_rgb, n_samples, cfg.density_clamp,
                   grad_points=self.g_unit if moves_cameras else None,
                   grad_points_levels=self.g_unit_levels if moves_cameras else None)
        if self.alpha is None:
            if cfg.opaque_floor:
                envmap.zero_floor_rays(self.origins, self.dirs, self.box_min, self.box_max, self.g_bg, n_rays)
            envmap.env_backward(self.dirs, self.g_bg, self.env_grad, n_rays)
        lr = self.lr_at(it)
        if moves_cameras:
            self._pose_gradients(self.poses, self.order, first, n_rays, n_samples, points_done=True)
            scale = lr / cfg.lr * min(1.0, 2.0 * ramp - 1.0)
            self.poses.step(cfg.pose_lr * scale, cfg.focal_lr * scale)
            if cfg.hold_pose_frame and it % HOLD_FRAME_EVERY == 0:
                self.poses.hold_frame()
        # The networks' weights in one launch; the table skips entries no sample touched; the
        # environment has no decay.
        adam.adam_matrices(*self._weight_arrays, lr, 0.9, 0.99, 1e-15, it, cfg.l2)
        for name in ("table", "env"):
            if name in self.params:
                m, v = self.moments[name]
                adam.adam_step(self.params[name], self.grads[name], m, v, lr, 0.9, 0.99, 1e-15, it, 0.0,
                               name == "table", self.field.table_rows if name == "table" else None)
        if it % cfg.occupancy_every == 0:
            warm = it < cfg.occupancy_warmup or self._in_rewarm(it)
            if warm and it >= cfg.occupancy_warmup and not self._rewarming:
                self.occupancy.fill(1)
            self._rewarming = warm and it >= cfg.occupancy_warmup
            self.update_occupancy(warm=warm)
        # Keep about target_samples samples per step.
        if n_samples > 0:
            scale = cfg.target_samples / n_samples
            self.n_rays = int(np.clip(n_rays * min(max(scale, 0.5), 2.0), 256, cfg.max_rays))
        return loss, n_samples

    def _pose_gradients(self, poses: PoseCorrections, order, first: int, n_rays: int, n_samples: int,
                        points_done: bool = False) -> None:
        """Add this step's gradients to the camera corrections `poses` of the views whose pixels
        order[first:first + n_rays] are (the field's backward has left the gradients at its
        encodings' inputs, and with `points_done` the samples' own in g_unit)."""
        f = self.field
        if f.fused:
            raise ValueError("refine_poses needs the layer-by-layer networks (the fused ones keep no input gradients)")
        if not points_done:
            hashgrid.encode_input_backward(self.points, f.params["table"], f.resolution, f.g_enc, self.g_unit,
                                           n_samples, f.cfg.features)
        sh.sh_input_backward(self.sdirs, f.g_color_in, GEO_FEATURES, self.g_dirs, n_samples)
        pose_gradient.ray_views(order, first, self.n_pixels, self.ray_view, n_rays)
        poses.backward(self.dirs, self.ts, self.starts, self.counts, self.g_unit, self.g_dirs, self.inv_extent,
                       self.near_plane, self.ray_view, n_rays)

    def refined_c2w(self) -> np.ndarray:
        """(n, 4, 4) the training views' camera-to-world poses as refined (as given where the
        poses are not refined)."""
        if self.poses is not None:
            return self.poses.poses()
        return self.c2w.to_numpy().astype(np.float64)

    def refined_intrinsics(self) -> np.ndarray:
        """(n, 4) the training views' intrinsics as refined (as given where the focal length is
        not refined)."""
        if self.poses is not None:
            return self.poses.corrected_intrinsics()
        return self.intrinsics.to_numpy().astype(np.float64)

    def align_views(self, views: Views, steps: int = 300, lr: float = 3e-4,
                    in_field_frame: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Held-out views' poses fitted to their images with the field frozen, as BARF scores a
        field trained with refined poses (the field's frame is the refined cameras', not quite
        the given one). The given poses are first moved by the similarity that maps the given
        training cameras onto the refined ones (`frame_similarity`), and their focal lengths
        scaled as the training views' were; then `steps` Adam steps (lr decaying tenfold) on a rigid
        correction per view. Adam's steps are about lr whatever the gradient's size, so where
        the gradient is mostly noise (few pixels) they walk at random: at 1e-3 the tiny test
        scene's 64 x 48 views walked from 3 px off to 4-11 px; at 3e-4 they came to 1 px.
        With `in_field_frame` the views' poses and intrinsics are already the field's (refined
        ones, say) and are fitted as they are. Returns (c2w (n, 4, 4), intrinsics (n, 4))."""
        from pipeline.calibration.rigid import frame_similarity, moved_by_similarity

        if self.poses is None:
            raise ValueError("align_views: the training views' poses were not refined")
        c2w = np.asarray(views.c2w, np.float64).copy()
        given = np.asarray(self.train.c2w, np.float64)
        refined = self.refined_c2w()
        if len(given) >= 3 and not in_field_frame:
            c2w = moved_by_similarity(c2w, *frame_similarity(given, refined))
        intrinsics = np.asarray(views.intrinsics, np.float64).copy()
        if not in_field_frame:
            intrinsics[:, :2] *= self.poses.focal_scale()
        distance = np.linalg.norm(c2w[:, :3, 3] - self.box.mean(axis=0), axis=1)
        aligned = PoseCorrections(c2w, intrinsics, pivot=self.cfg.pose_pivot * distance)
        images = np.asarray(views.images, np.float32)
        if views.alpha is not None:
            images = images * views.alpha[..., None] + (1.0 - views.alpha[..., None])
        images = _nd(np.round(np.clip(images, 0, 1) * 255.0), ti.u8)
        n_views, h, w = views.images.shape[:3]
        n_rays = min(self.n_rays, self.cfg.max_rays)
        order = ti.ndarray(ti.i32, shape=(n_rays,))
        rng = np.random.default_rng(self.cfg.seed + 7)
        for k in range(steps):
            order.from_numpy(rng.integers(0, n_views * h * w, n_rays).astype(np.int32))
            aligned.apply()
            rays.pixel_rays(images, 1.0 / 255.0, aligned.c2w, aligned.intrinsics, order, 0, self.origins, self.dirs,
                            self.target, self.jitter, self.cfg.seed + 1, k + 1, n_rays, self.near_plane)
            n_samples = self._march(n_rays)
            sigma, rgb = self.field.forward(self.points, self.sdirs, n_samples)
            self._scored_background(n_rays)
            render.composite_train(sigma, rgb, self.delta, self.starts, self.counts, self.bg, self.target,
                                   self.g_sigma, self.g_rgb, self.g_bg, self.ray_loss, n_rays, self.cfg.t_stop)
            self.field.backward(self.points, self.g_sigma, self.g_rgb, n_samples, self.cfg.density_clamp,
                                inputs_only=True)  # the field stays as trained
            self._pose_gradients(aligned, order, 0, n_rays, n_samples)
            aligned.step(lr * 0.1 ** (k / max(steps - 1, 1)))
        return aligned.poses(), aligned.corrected_intrinsics()

    def _next_pixels(self, n: int) -> int:
        """Where this step's n pixels start in the device's pixel order (flat indices image *
        pixels + pixel), drawn afresh once an epoch's worth is used: every training pixel once
        per epoch in a random order, or (shuffle off) as many drawn with replacement. A short
        training sees more distinct pixels without replacement."""
        total = self.train.images.shape[0] * self.n_pixels
        size = self.order.shape[0]  # an epoch, or more where a step's rays outnumber the pixels
        if self._cursor + n > size:
            if self.cfg.shuffle:
                order = np.concatenate([self.rng.permutation(total) for _ in range(-(-size // total))])[:size]
            else:
                order = self.rng.integers(0, total, size)
            self.order.from_numpy(order.astype(np.int32))
            self._cursor = 0
        first = self._cursor
        self._cursor += n
        return first

    def _march(self, n_rays: int) -> int:
        """The rays' samples, packed in ray order on a CPU, by one atomic counter on a GPU
        (kernels/nerf/march.py says why the two)."""
        if on_cpu():
            march.march_count(self.origins, self.dirs, self.box_min, self.box_max, self.occupancy, self.cfg.step_size,
                              self.jitter, self.counts, n_rays, self.max_per_ray)
            n = march.exclusive_scan(self.counts, self.starts, n_rays, self.capacity)
            march.march_write(self.origins, self.dirs, self.box_min, self.box_max, self.occupancy,
                              self.cfg.step_size, self.jitter, self.starts, self.counts, self.points, self.sdirs,
                              self.delta, self.ts, n_rays)
            return n
        return march.march_samples(self.origins, self.dirs, self.box_min, self.box_max, self.occupancy,
                                   self.cfg.step_size, self.jitter, self.sample_total, self.starts, self.counts,
                                   self.segment_offsets, self.points, self.sdirs, self.delta, self.ts, n_rays,
                                   self.max_per_ray, self.capacity)

    @property
    def rewarming(self) -> bool:
        """Whether the occupancy grid is being rewarmed (every cell marched, none culled)."""
        return self._rewarming

    def _in_rewarm(self, it: int) -> bool:
        """Whether step `it` lies in a rewarm: the occupancy_warmup steps from each multiple of
        the rewarm interval, unless the grid would not have as many steps again to cull before the
        end (the depth renderer marches every cell the last bitfield holds)."""
        cfg = self.cfg
        if self._rewarm_every <= 0:
            return False
        start = it - it % self._rewarm_every
        return start > 0 and it - start < cfg.occupancy_warmup and start + 2 * cfg.occupancy_warmup <= cfg.iterations

    def update_occupancy(self, warm: bool = False) -> None:
        """Refresh the density estimates from the field and the bitfield: while `warm`, every
        cell is sampled and every cell stays occupied; after that, a random share of the cells
        plus every occupied one."""
        cfg = self.cfg
        cells = int(np.prod(self.density_grid.shape))
        self._occupancy_updates += 1
        occupancy.decay(self.density_grid, cfg.occupancy_decay)
        chunk = self.capacity  # cells chosen from a chunk of the grid fit the sample buffers
        for first in range(0, cells, chunk):
            count = occupancy.choose_cells(self.occupancy, first, chunk, int(warm), cfg.occupancy_uniform, cfg.seed,
                                           self._occupancy_updates, self.sample_total, self.cell_list, self.points)
            if count:
                sigma = self.field.sigma_only(self.points, count)
                occupancy.splat_max(self.density_grid, self.cell_list, sigma, count)
        if warm:
            return
        # As Instant-NGP: early on, when no density has grown yet, the mean keeps the grid from
        # emptying; later the fixed threshold (below the depth threshold m) decides.
        threshold = min(occupancy.grid_mean(self.density_grid), cfg.occupancy_threshold)
        self.occupied_fraction = occupancy.binarize(self.density_grid, self.occupancy, threshold) / cells

    def occupied_cells(self) -> np.ndarray:
        """(k, 3) world positions of the occupied cells' centres."""
        occ = self.occupancy.to_numpy()
        idx = np.argwhere(occ > 0)
        return self.box[0] + (idx + 0.5) / np.array(occ.shape) * (self.box[1] - self.box[0])

    # -- rendering ----------------------------------------------------------------------------

    def render_view(self, c2w: np.ndarray, intr: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb (h, w, 3), expected distance along the ray from the camera, times the opacity (h, w),
        opacity (h, w)) of a camera."""
        n = width * height
        d = pixel_directions(width, height, *intr).reshape(n, 3) @ c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = c2w[:3, 3] + self.near_plane * d
        out = np.zeros((n, 5), np.float32)
        r = self.cfg.max_rays
        for first in range(0, n, r):
            k = min(r, n - first)
            self.origins.from_numpy(np.pad(o[first:first + k], ((0, r - k), (0, 0))).astype(np.float32))
            self.dirs.from_numpy(np.pad(d[first:first + k], ((0, r - k), (0, 0))).astype(np.float32))
            self.jitter.from_numpy(np.full(r, 0.5, np.float32))
            march.march_count(self.origins, self.dirs, self.box_min, self.box_max, self.occupancy, self.cfg.step_size,
                              self.jitter, self.counts, k, self.max_per_ray)
            counts = self.counts.to_numpy()[:k]
            # Split into groups of rays whose samples fit the buffers.
            edges = [0]
            total = 0
            for i, c in enumerate(counts):
                if total + c > self.capacity:
                    edges.append(i)
                    total = 0
                total += c
            edges.append(k)
            for a, b in zip(edges[:-1], edges[1:]):
                m = b - a
                self.origins.from_numpy(np.pad(o[first + a:first + b], ((0, r - m), (0, 0))).astype(np.float32))
                self.dirs.from_numpy(np.pad(d[first + a:first + b], ((0, r - m), (0, 0))).astype(np.float32))
                ns = self._march(m)
                sigma, rgb = self.field.forward(self.points, self.sdirs, ns)
                self._scored_background(m)
                render.composite_forward(sigma, rgb, self.delta, self.ts, self.starts, self.counts, self.bg,
                                         self.out_rgb, self.out_depth, self.out_opacity, m, self.cfg.t_stop)
                out[first + a:first + b, :3] = self.out_rgb.to_numpy()[:m]
                opacity = self.out_opacity.to_numpy()[:m]
                # The samples' distances start at the near plane: the camera is that much nearer.
                out[first + a:first + b, 3] = self.out_depth.to_numpy()[:m] + self.near_plane * opacity
                out[first + a:first + b, 4] = opacity
        out = out.reshape(height, width, 5)
        return out[..., :3], out[..., 3], out[..., 4]

    def _scored_background(self, n_rays: int) -> None:
        """self.bg of the first n_rays rays as a view is scored against: the environment map
        (black through the box's floor with opaque_floor), or white for cut-out images, which
        are scored on white."""
        if self.alpha is None:
            envmap.env_forward(self.dirs, self.env, self.bg, n_rays)
            if self.cfg.opaque_floor:
                envmap.zero_floor_rays(self.origins, self.dirs, self.box_min, self.box_max, self.bg, n_rays)
        else:
            self.bg.fill(1.0)

    def warm_start(self, state: dict[str, np.ndarray]) -> None:
        """Start from another training's field and environment map (its `state()`, of the same
        field configuration), with fresh Adam moments and the occupancy grid marched through
        again from the start, as for a new field: the scene may have changed since (objects taken
        away or moved), and a culled cell would never see them."""
        field = {k[len("field/"):]: v for k, v in state.items() if k.startswith("field/")}
        mine = self.field.state()
        wrong = [k for k in mine if k not in field or np.shape(field[k]) != mine[k].shape]
        if wrong:
            raise ValueError(f"the field to start from differs from this one in {', '.join(wrong)}")
        self.field.load_state(field)
        if "env" in self.params and "env" in state:
            self.env.from_numpy(np.asarray(state["env"], np.float32))

    def state(self) -> dict[str, np.ndarray]:
        s = {f"field/{k}": v for k, v in self.field.state().items()}
        s["env"] = self.env.to_numpy()
        s["occupancy"] = self.occupancy.to_numpy()
        s["density_grid"] = self.density_grid.to_numpy()
        s["box"] = self.box
        return s
