"""Camera rays for chosen pixels of the training images.

images (n_img, h, w, 3): values in [0, 1] once multiplied by `scale` (floats with scale 1, or
8-bit codes with scale 1/255); c2w (n_img, 4, 4) OpenGL axes;
intrinsics (n_img, 4) = fx, fy, cx, cy with pixel centres at +0.5. The pixels of a step are
order[first : first + n_rays], flat indices image * h * w + row * w + col into an order the host
draws once per epoch and keeps on the device (no per-step upload). Writes unit directions,
origins, the target colours and each ray's marching jitter in [0, 1), a hash of (seed, step,
ray): the same on every device and thread count, and nothing to upload.
"""

import taichi as ti

from kernels.launch import kernel


@ti.func
def hash_uniform(a: ti.u32, b: ti.u32, c: ti.u32) -> ti.f32:
    """A uniform number in [0, 1) from three integers (the PCG output permutation applied
    three times, folding one word in each time)."""
    h = ti.u32(0x9E3779B9)
    for k in ti.static(range(3)):
        word = a if k == 0 else (b if k == 1 else c)
        h = (h ^ word) * ti.u32(747796405) + ti.u32(2891336453)
        h = ((h >> ((h >> ti.u32(28)) + ti.u32(4))) ^ h) * ti.u32(277803737)
        h = (h >> ti.u32(22)) ^ h
    return ti.f32(h >> ti.u32(8)) * (1.0 / 16777216.0)


@ti.func
def pixel_of(order: ti.template(), first: ti.i32, r: ti.i32, h: ti.i32, w: ti.i32) -> ti.math.ivec3:
    """(image, row, col) of ray r."""
    flat = order[first + r]
    px = flat % (h * w)
    return ti.math.ivec3(flat // (h * w), px // w, px % w)


@kernel
def pixel_rays(images: ti.types.ndarray(), scale: ti.f32, c2w: ti.types.ndarray(), intrinsics: ti.types.ndarray(),
               order: ti.types.ndarray(), first: ti.i32, origins: ti.types.ndarray(), dirs: ti.types.ndarray(),
               target: ti.types.ndarray(), jitter: ti.types.ndarray(), seed: ti.i32, step: ti.i32, n_rays: ti.i32,
               near: ti.f32):
    """Rays of the pixels order[first:first + n_rays]: unit directions, origins `near` (world
    units) in front of their camera (a near plane: nothing closer is sampled), target colours,
    and each ray's jitter."""
    h, w = images.shape[1], images.shape[2]
    for r in range(n_rays):
        p = pixel_of(order, first, r, h, w)
        img = p[0]
        x = (p[2] + 0.5 - intrinsics[img, 2]) / intrinsics[img, 0]
        y = -(p[1] + 0.5 - intrinsics[img, 3]) / intrinsics[img, 1]
        d = ti.math.vec3(0.0)
        for k in ti.static(range(3)):
            d[k] = c2w[img, k, 0] * x + c2w[img, k, 1] * y - c2w[img, k, 2]
        d = d.normalized()
        for k in ti.static(range(3)):
            dirs[r, k] = d[k]
            origins[r, k] = c2w[img, k, 3] + near * d[k]
            target[r, k] = ti.f32(images[img, p[1], p[2], k]) * scale
        jitter[r] = hash_uniform(ti.u32(seed), ti.u32(step), ti.u32(r))


@kernel
def composite_target(alpha: ti.types.ndarray(), order: ti.types.ndarray(), first: ti.i32, bg: ti.types.ndarray(),
                     target: ti.types.ndarray(), seed: ti.i32, step: ti.i32, n_rays: ti.i32):
    """For cut-out images with alpha (n_img, h, w): a random background colour per ray (bg, a
    hash as the jitter's), and target = a * target + (1 - a) * bg."""
    h, w = alpha.shape[1], alpha.shape[2]
    for r in range(n_rays):
        p = pixel_of(order, first, r, h, w)
        a = alpha[p[0], p[1], p[2]]
        for k in ti.static(range(3)):
            bg[r, k] = hash_uniform(ti.u32(seed) ^ ti.u32(0x5BD1E995), ti.u32(step), ti.u32(3 * r + k))
            target[r, k] = a * target[r, k] + (1.0 - a) * bg[r, k]
