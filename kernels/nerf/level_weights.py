"""Coarse-to-fine hash encoding (BARF's annealing, for a multiresolution hash grid): each level's
features are scaled by a weight in [0, 1], so that early in training the field is built from the
coarse levels only and the finer ones fade in. The same scale applies to the gradient that flows
back into the level's table entries (the chain rule through the scaling)."""

import taichi as ti

from kernels.launch import kernel


@kernel
def scale_levels(enc: ti.types.ndarray(), weights: ti.types.ndarray(), n_samples: ti.i32, features: ti.i32):
    """enc[s, l * features + f] *= weights[l] for s < n_samples (also used on the encoding's
    gradient before it is scattered into the tables)."""
    width = enc.shape[1]
    for s, j in ti.ndrange(n_samples, width):
        enc[s, j] *= weights[j // features]
