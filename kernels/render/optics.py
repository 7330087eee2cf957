"""Dielectric optics: exact unpolarized Fresnel reflectance, refraction, reflection.

Conventions: `d` is the unit propagation direction, `n` a unit normal on the side the ray
comes from (dot(d, n) < 0), `eta` = n_incident / n_transmitted.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward only: halves compile time


@wp.func
def reflect(d: wp.vec3, n: wp.vec3) -> wp.vec3:
    return d - 2.0 * wp.dot(d, n) * n


@wp.func
def fresnel_dielectric(cos_i: float, eta: float) -> float:
    """Fraction of light reflected at a smooth interface; 1 under total internal reflection.

    cos_i: cosine of the incidence angle (>= 0); eta = n_i / n_t.
    """
    sin2_t = eta * eta * (1.0 - cos_i * cos_i)
    if sin2_t >= 1.0:
        return 1.0
    cos_t = wp.sqrt(1.0 - sin2_t)
    # With n_i = eta and n_t = 1 (only the ratio matters).
    rs = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    rp = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    return 0.5 * (rs * rs + rp * rp)


@wp.func
def refract(d: wp.vec3, n: wp.vec3, eta: float) -> wp.vec3:
    """Snell refraction of `d` through a surface with normal `n` facing the incoming ray.

    The caller checks total internal reflection first (fresnel_dielectric == 1).
    """
    cos_i = -wp.dot(d, n)
    sin2_t = eta * eta * (1.0 - cos_i * cos_i)
    cos_t = wp.sqrt(wp.max(0.0, 1.0 - sin2_t))
    return wp.normalize(eta * d + (eta * cos_i - cos_t) * n)
