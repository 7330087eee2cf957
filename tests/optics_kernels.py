"""Test-only Warp kernels that expose the optics functions to the host."""

import warp as wp

from kernels.render.optics import fresnel_dielectric, refract

wp.set_module_options({"enable_backward": False})


@wp.kernel
def fresnel_kernel(cos_i: wp.array(dtype=float), eta: float, out: wp.array(dtype=float)):
    i = wp.tid()
    out[i] = fresnel_dielectric(cos_i[i], eta)


@wp.kernel
def refract_kernel(d: wp.array(dtype=wp.vec3), n: wp.vec3, eta: float, out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = refract(wp.normalize(d[i]), n, eta)
