"""Marker corners refined by edge fitting, against a rendered marker whose corners are known."""

import numpy as np

from pipeline.calibration.markers import Detection, refine_edges, srgb_to_linear


def _rendered_marker(corners: np.ndarray, size=(96, 96), margin_px: float = 2.0, supersample: int = 16) -> np.ndarray:
    """8-bit sRGB image of a black square with the given corners (pixel centres at integers),
    a white margin `margin_px` wide around it and a mid-grey board beyond, as the board's
    checker sits around its markers; box-filtered from `supersample` samples a pixel in linear
    light, as a renderer's pixel is."""
    h, w = size
    s = supersample
    ys, xs = np.mgrid[0:h * s, 0:w * s]
    x = (xs + 0.5) / s - 0.5
    y = (ys + 0.5) / s - 0.5
    centre = corners.mean(0)
    # Signed distance outside the (convex) square: the largest over its edges' outward normals.
    dist = np.full(x.shape, -np.inf)
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        t = (b - a) / np.linalg.norm(b - a)
        n = np.array([-t[1], t[0]])
        if np.dot(n, (a + b) / 2 - centre) < 0:
            n = -n
        dist = np.maximum(dist, (x - a[0]) * n[0] + (y - a[1]) * n[1])
    linear = np.where(dist < 0, 0.02, np.where(dist < margin_px, 0.9, 0.2))
    linear = linear.reshape(h, s, w, s).mean((1, 3))
    srgb = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def test_corners_are_unbiased_with_a_grey_board_beyond_a_thin_margin():
    """A darker board 3 px beyond the marker's edge must not pull the corners inwards (read
    from the far ends of each profile, the bright level was the grey's, and every corner sat
    0.45 px inside: markers looked smaller and every camera farther away)."""
    rng = np.random.default_rng(3)
    radial = []
    for _ in range(8):
        angle = rng.uniform(0, np.pi / 2)
        half = rng.uniform(14, 20)
        centre = np.array([48.0, 48.0]) + rng.uniform(-2, 2, 2)
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        corners = centre + np.array([[-half, -half], [half, -half], [half, half], [-half, half]]) @ rot.T
        image = _rendered_marker(corners, margin_px=3.0)
        guess = corners + rng.uniform(-0.7, 0.7, corners.shape)
        refined = refine_edges(srgb_to_linear(image), Detection(guess, np.zeros((4, 3)), np.zeros(4, int)))
        outward = corners - corners.mean(0)
        outward /= np.linalg.norm(outward, axis=1, keepdims=True)
        radial += list(((refined.image_points - corners) * outward).sum(1))
    assert np.abs(radial).max() < 0.15, radial
    assert abs(np.mean(radial)) < 0.03, np.mean(radial)
