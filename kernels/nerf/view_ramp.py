"""Coarse-to-fine view dependence: the colour network sees each sample's direction scaled by s
in [0, 1]. Its spherical-harmonic encoding of degree l scales as s^l (kernels/nerf/sh.py), so at
s = 0 colour cannot depend on the view, and the photometric loss can only be met by putting
surfaces where the views agree; raised to 1, the view-dependent terms return one degree after
another. Early in training this keeps a field from explaining a plain surface (the table's
margin) by a surface at the wrong height whose colour changes with the view."""

import taichi as ti

from kernels.launch import kernel


@kernel
def scale_directions(sample_dirs: ti.types.ndarray(), n_samples: ti.i32, scale: ti.f32):
    for s in range(n_samples):
        for k in ti.static(range(3)):
            sample_dirs[s, k] *= scale
