"""Near-camera gradient scaling ("Floaters No More", Philip and Deschaintre, EGSR 2023).

A volume element close to a camera is crossed by many of that camera's rays and by few of the
others', so the photometric loss pulls hard on density there: a single view can paint its own
details (its noise included) into the space in front of it, and the other views never see the
floater well enough to remove it. Scaling each sample's gradients by min(1, (t / d)^2), t its
distance from its camera, evens out how strongly a region is trained per unit of what all
cameras see of it. Beyond d the gradients are untouched.
"""

import taichi as ti

from kernels.launch import kernel


@kernel
def scale_near_camera(t: ti.types.ndarray(), grad_sigma: ti.types.ndarray(), grad_rgb: ti.types.ndarray(),
                      n_samples: ti.i32, distance: ti.f32):
    """grad_sigma[s] and grad_rgb[s] times min(1, (t[s] / distance)^2) for s < n_samples."""
    inv = 1.0 / distance
    for s in range(n_samples):
        u = t[s] * inv
        if u < 1.0:
            k = u * u
            grad_sigma[s] *= k
            for c in ti.static(range(3)):
                grad_rgb[s, c] *= k
