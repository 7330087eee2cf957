"""Real spherical harmonics up to degree 3 (16 coefficients) of unit view directions, the
colour network's view encoding (as in Instant-NGP). Directions are inputs, so no backward."""

import taichi as ti


@ti.kernel
def sh_encode(dirs: ti.types.ndarray(), out: ti.types.ndarray(), col: ti.i32, n: ti.i32):
    """dirs (n, 3) unit vectors -> out[:, col:col + 16]."""
    for i in range(n):
        x, y, z = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        xx, yy, zz = x * x, y * y, z * z
        out[i, col + 0] = 0.28209479177387814
        out[i, col + 1] = -0.48860251190291987 * y
        out[i, col + 2] = 0.48860251190291987 * z
        out[i, col + 3] = -0.48860251190291987 * x
        out[i, col + 4] = 1.0925484305920792 * x * y
        out[i, col + 5] = -1.0925484305920792 * y * z
        out[i, col + 6] = 0.94617469575755997 * zz - 0.31539156525251999
        out[i, col + 7] = -1.0925484305920792 * x * z
        out[i, col + 8] = 0.54627421529603959 * (xx - yy)
        out[i, col + 9] = 0.59004358992664352 * y * (-3.0 * xx + yy)
        out[i, col + 10] = 2.8906114426405538 * x * y * z
        out[i, col + 11] = 0.45704579946446572 * y * (1.0 - 5.0 * zz)
        out[i, col + 12] = 0.3731763325901154 * z * (5.0 * zz - 3.0)
        out[i, col + 13] = 0.45704579946446572 * x * (1.0 - 5.0 * zz)
        out[i, col + 14] = 1.4453057213202769 * z * (xx - yy)
        out[i, col + 15] = 0.59004358992664352 * x * (-xx + 3.0 * yy)
