"""A sparsity prior on the samples' opacity: weight x the mean over rays of sum_i alpha_i, with
alpha_i = 1 - exp(-sigma_i delta_i) over each ray's samples up to its stopping point (T < t_stop),
as the renderer composites them (kernels/nerf/render.py).

The photometric loss pays for a thin haze wherever it helps one view's pixels a little (the
table seen through glass from a low camera, a vessel's refracted inside), and nothing takes it
away where the other views do not need it. The prior charges every sample for its opacity,
unweighted by transmittance, so a haze costs what it covers; alpha saturates, so an opaque
surface's charge is about one sample's and its density is left where the colours put it.
    dL/dsigma_i = scale delta_i exp(-sigma_i delta_i),   scale = weight / n_rays.
"""

import taichi as ti

from kernels.launch import kernel


@kernel
def opacity_prior_backward(sigma: ti.types.ndarray(), delta: ti.types.ndarray(), ray_start: ti.types.ndarray(),
                           ray_count: ti.types.ndarray(), grad_sigma: ti.types.ndarray(), n_rays: ti.i32,
                           t_stop: ti.f32, weight: ti.f32) -> ti.f64:
    """The prior's value returned; its gradient added into grad_sigma."""
    total = ti.f64(0.0)
    scale = weight / ti.max(n_rays, 1)
    for r in range(n_rays):
        start = ray_start[r]
        trans = 1.0
        loss = 0.0
        for s in range(start, start + ray_count[r]):
            if trans < t_stop:
                break
            keep = ti.exp(-sigma[s] * delta[s])
            loss += 1.0 - keep
            grad_sigma[s] += scale * delta[s] * keep
            trans *= keep
        total += ti.f64(scale * loss)
    return total
