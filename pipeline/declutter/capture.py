"""What the cameras see of the pile at one step: the capture rig's colour views (the NeRF's
training images) and the depth camera's view, ray traced in Warp as the scene stage renders
them, from the scene's own render settings.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np


def render_views(renderer, cameras: list, render: dict, seed: int):
    """The views (pipeline/nerf/trainer.Views) of `cameras`, 8-bit sRGB as a capture gives them,
    at the scene's training spp; `seed` fixes the render noise."""
    from pipeline.nerf.trainer import Views
    from pipeline.scenes.renderer import srgb8, view_seed

    def one(i: int) -> np.ndarray:
        linear = renderer.render(cameras[i], render["spp"], render["max_bounces"],
                                 light_samples=render["light_samples"], seed=view_seed(seed, i))
        return srgb8(linear, render["exposure"])

    # Warp's CPU kernels run on one core and release the GIL: one thread per core.
    workers = 1 if renderer.device != "cpu" else max(1, min(os.cpu_count() or 1, 8))
    with ThreadPoolExecutor(workers) as pool:
        images = list(pool.map(one, range(len(cameras))))
    return Views(np.stack(images).astype(np.float32) / 255.0, np.stack([c.c2w for c in cameras]).astype(np.float32),
                 np.array([[c.fx, c.fy, c.cx, c.cy] for c in cameras], np.float32))


def camera_depth(renderer, camera, kind: str, sensor_model, seed: int) -> np.ndarray:
    """(h, w) float32 z-depth of the depth camera, NaN holes: the structured-light sensor's
    (`sensor`) or the true first surface (`truth`)."""
    if kind == "sensor":
        from pipeline.scenes.renderer import view_seed

        return renderer.sensor(camera, sensor_model, seed=view_seed(seed, 10**6)).astype(np.float32)
    if kind == "truth":
        first, _, _ = renderer.ground_truth(camera)
        return first.astype(np.float32)
    raise ValueError(f"depth camera kind {kind!r}: expected sensor or truth")
