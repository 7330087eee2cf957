"""Image scores of a rendered view: SSIM against its closed form and its known properties."""

import numpy as np
import pytest

from pipeline.nerf.evaluation import psnr, ssim


def test_ssim_of_two_flat_images_is_the_luminance_term():
    # No variance anywhere: SSIM = (2ab + C1) / (a^2 + b^2 + C1), the contrast-structure term is 1.
    a, b, c1 = 0.3, 0.5, 0.01 ** 2
    x, y = np.full((40, 50, 3), a), np.full((40, 50, 3), b)
    assert ssim(x, y) == pytest.approx((2 * a * b + c1) / (a * a + b * b + c1), rel=1e-9)


def test_ssim_is_one_for_the_same_image_and_falls_with_noise():
    rng = np.random.default_rng(0)
    ref = rng.random((48, 64, 3))
    assert ssim(ref, ref) == pytest.approx(1.0)
    scores = [ssim(ref + s * rng.standard_normal(ref.shape), ref) for s in (0.02, 0.05, 0.1, 0.2)]
    assert all(a > b for a, b in zip(scores, scores[1:]))
    assert scores[0] < 1.0
    # Structure, not only error: on a smooth image a constant offset costs SSIM far less than
    # noise of the same PSNR.
    smooth = np.broadcast_to(np.linspace(0.2, 0.8, 64)[None, :, None], (48, 64, 3))
    shifted = smooth + 0.05
    noisy = smooth + 0.05 * rng.choice([-1, 1], size=smooth.shape)
    assert psnr(shifted, smooth) == pytest.approx(psnr(noisy, smooth))
    assert ssim(shifted, smooth) > ssim(noisy, smooth) + 0.3


def test_ssim_refuses_images_of_different_shapes():
    with pytest.raises(ValueError, match="differ in shape"):
        ssim(np.zeros((10, 12, 3)), np.zeros((12, 10, 3)))
