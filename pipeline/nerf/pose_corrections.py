"""Learned corrections of a set of cameras on the device: a rigid correction per view (a turn
about a point on its optical axis and a move) and, optionally, one focal-length scale all views
share, each with its Adam state (kernels/nerf/pose_gradient.py differentiates them). The
trainer refines its training views' cameras with one; held-out views are aligned to a frozen
field with another (Trainer.align_views)."""

from __future__ import annotations

import numpy as np
import taichi as ti

from kernels.nerf import adam, pose_gradient


def _nd(values: np.ndarray) -> ti.Ndarray:
    a = ti.ndarray(ti.f32, shape=values.shape)
    a.from_numpy(np.asarray(values, np.float32))
    return a


class PoseCorrections:
    def __init__(self, c2w: np.ndarray, intrinsics: np.ndarray, refine_focal: bool = False,
                 pivot: np.ndarray | None = None, dolly: np.ndarray | None = None):
        """`pivot` (n,): how far in front of each camera, on its optical axis, lies the point its
        correction turns it about (world units; None: its own centre). `dolly` (n,): with
        refine_focal, how far in front of each camera lies the scene: a focal length f exp(rho)
        moves the camera back along its axis by dolly (exp(rho) - 1), so that the scene keeps
        its size in the image and the focal correction is left with what perspective tells
        (a longer focal length alone would magnify it, which the field would learn instead)."""
        n = len(c2w)
        self.refine_focal = refine_focal
        self.pivot = _nd(np.zeros(n) if pivot is None else pivot)
        self.dolly = _nd(np.zeros(n) if dolly is None or not refine_focal else dolly)
        self.c2w0 = _nd(c2w)
        self.intrinsics0 = _nd(intrinsics)
        self.c2w = _nd(c2w)
        """The corrected camera-to-world poses (n, 4, 4), as `apply` last made them."""
        self.intrinsics = _nd(intrinsics)
        """The corrected intrinsics (n, 4: fx, fy, cx, cy), as `apply` last made them."""
        self.twist = _nd(np.zeros((n, 6)))
        self.log_focal = _nd(np.zeros(1))
        self.grad_twist = _nd(np.zeros((n, 6)))
        self.grad_focal = _nd(np.zeros(1))
        self._moments = [_nd(np.zeros((n, 6))), _nd(np.zeros((n, 6))), _nd(np.zeros(1)), _nd(np.zeros(1))]
        self._steps = 0

    def apply(self) -> None:
        """c2w and intrinsics from the given ones and the current corrections."""
        pose_gradient.apply_twists(self.c2w0, self.twist, self.pivot, self.dolly, self.log_focal, self.c2w)
        if self.refine_focal:
            pose_gradient.apply_focal(self.intrinsics0, self.log_focal, self.intrinsics)

    def backward(self, dirs, ts, starts, counts, grad_unit, grad_dirs, inv_extent, near: float, ray_view,
                 n_rays: int) -> None:
        """Add this step's rays' share to the corrections' gradients (pose_gradient.twist_backward)."""
        pose_gradient.twist_backward(dirs, ts, starts, counts, grad_unit, grad_dirs, inv_extent, near, ray_view,
                                     self.c2w, self.pivot, self.dolly, self.grad_twist, self.grad_focal, n_rays)

    def step(self, lr: float, focal_lr: float | None = None) -> None:
        """One Adam step of the corrections at learning rate lr (radians and world units a step)
        and focal_lr (log focal scale a step; None: lr); zeroes the gradients."""
        self._steps += 1
        m, v, mf, vf = self._moments
        adam.adam_step(self.twist, self.grad_twist, m, v, lr, 0.9, 0.99, 1e-15, self._steps, 0.0, False)
        if self.refine_focal:
            adam.adam_step(self.log_focal, self.grad_focal, mf, vf, lr if focal_lr is None else focal_lr, 0.9, 0.99,
                           1e-15, self._steps, 0.0, False)
        else:
            self.grad_focal.fill(0)

    def hold_frame(self) -> None:
        """Take out of the corrections the similarity (scale, turn and shift of all the cameras
        together) that best maps the given cameras onto the corrected ones (`frame_similarity`:
        the turn from their orientations, scale and shift from their centres), so that the
        corrected cameras keep the given ones' frame: their scale and placement come from the
        calibration's board, which a NeRF cannot see (left free, they drifted by 0.1-0.15 %
        in scale). Needs 3 views or more."""
        from scipy.spatial.transform import Rotation

        from pipeline.calibration.rigid import frame_similarity, moved_by_similarity

        c2w0 = self.c2w0.to_numpy().astype(np.float64)
        if len(c2w0) < 3:
            return
        self.apply()
        c2w = self.c2w.to_numpy().astype(np.float64)
        scale, rot, shift = frame_similarity(c2w0, c2w)
        # The corrected cameras moved back by the inverse of that similarity.
        held = moved_by_similarity(c2w, 1.0 / scale, rot.T, -rot.T @ shift / scale)
        held_centre = held[:, :3, 3]
        twist = np.empty((len(c2w0), 6))
        twist[:, :3] = Rotation.from_matrix(held[:, :3, :3] @ np.transpose(c2w0[:, :3, :3], (0, 2, 1))).as_rotvec()
        turn = Rotation.from_rotvec(twist[:, :3]).as_matrix()
        z = c2w0[:, :3, 2]
        turned = np.einsum("nij,nj->ni", turn, z)
        swing = self.pivot.to_numpy().astype(np.float64)[:, None] * (turned - z)
        swing += self.dolly.to_numpy().astype(np.float64)[:, None] * (self.focal_scale() - 1.0) * turned
        twist[:, 3:] = held_centre - c2w0[:, :3, 3] - swing
        self.twist.from_numpy(twist.astype(np.float32))

    def poses(self) -> np.ndarray:
        """(n, 4, 4) the corrected camera-to-world poses, float64."""
        self.apply()
        return self.c2w.to_numpy().astype(np.float64)

    def corrected_intrinsics(self) -> np.ndarray:
        """(n, 4) the corrected intrinsics, float64."""
        self.apply()
        return self.intrinsics.to_numpy().astype(np.float64)

    def focal_scale(self) -> float:
        """The shared focal lengths' factor (1 unless refine_focal)."""
        return float(np.exp(self.log_focal.to_numpy()[0]))
