"""Camera rays for chosen pixels of the training images.

images (n_img, h, w, 3) linear or sRGB values in [0, 1]; c2w (n_img, 4, 4) OpenGL axes;
intrinsics (n_img, 4) = fx, fy, cx, cy with pixel centres at +0.5; pixels (r, 2) = (image, row *
w + col). Writes unit directions, origins and the target colours.
"""

import taichi as ti


@ti.kernel
def pixel_rays(images: ti.types.ndarray(), c2w: ti.types.ndarray(), intrinsics: ti.types.ndarray(),
               pixels: ti.types.ndarray(), origins: ti.types.ndarray(), dirs: ti.types.ndarray(),
               target: ti.types.ndarray(), n_rays: ti.i32):
    width = images.shape[2]
    for r in range(n_rays):
        img = pixels[r, 0]
        row = pixels[r, 1] // width
        col = pixels[r, 1] % width
        x = (col + 0.5 - intrinsics[img, 2]) / intrinsics[img, 0]
        y = -(row + 0.5 - intrinsics[img, 3]) / intrinsics[img, 1]
        d = ti.math.vec3(0.0)
        for k in ti.static(range(3)):
            d[k] = c2w[img, k, 0] * x + c2w[img, k, 1] * y - c2w[img, k, 2]
        d = d.normalized()
        for k in ti.static(range(3)):
            dirs[r, k] = d[k]
            origins[r, k] = c2w[img, k, 3]
            target[r, k] = images[img, row, col, k]


@ti.kernel
def composite_target(alpha: ti.types.ndarray(), pixels: ti.types.ndarray(), bg: ti.types.ndarray(),
                     target: ti.types.ndarray(), n_rays: ti.i32):
    """target = a * target + (1 - a) * bg for cut-out images with alpha (n_img, h, w)."""
    width = alpha.shape[2]
    for r in range(n_rays):
        a = alpha[pixels[r, 0], pixels[r, 1] // width, pixels[r, 1] % width]
        for k in ti.static(range(3)):
            target[r, k] = a * target[r, k] + (1.0 - a) * bg[r, k]
