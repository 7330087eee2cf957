"""Depth rendering against analytic fields written into the model format: a density slab and a
sphere whose threshold surfaces are known exactly, an opaque slab, and a field that never
exceeds m."""

import json
import math
from dataclasses import asdict

import numpy as np
import pytest

ti = pytest.importorskip("taichi")

from pipeline.cameras import Camera, look_at  # noqa: E402
from pipeline.nerf.field import FieldConfig  # noqa: E402

M = 15.0
BOX = np.array([[-0.1, -0.1, 0.0], [0.1, 0.1, 0.2]])


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu():
    ti.init(arch=ti.cpu, default_fp=ti.f32, offline_cache=True, log_level=ti.WARN)
    yield


def analytic_model(raw_of, res: int = 96, box=BOX, grids: dict | None = None) -> dict:
    """model.npz arrays whose log density is `raw_of(world points)` interpolated trilinearly
    from one dense hash-grid level: feature 0 holds the value, two hidden ReLUs pass it through
    as relu(f) - relu(-f) = f."""
    log2_table = math.ceil(math.log2((res + 1) ** 3))
    fc = FieldConfig(levels=1, features=2, log2_table=log2_table, base_resolution=res, max_resolution=res, hidden=2)
    side = res + 1
    k, j, i = np.meshgrid(np.arange(side), np.arange(side), np.arange(side), indexing="ij")
    corners = np.stack([i, j, k], -1).reshape(-1, 3) / res  # index i + side (j + side k)
    world = box[0] + corners * (box[1] - box[0])
    table = np.zeros((1, 2 ** log2_table, 2), np.float32)
    table[0, :side ** 3, 0] = raw_of(world)
    w1 = np.array([[1.0, 0.0], [-1.0, 0.0]], np.float32)
    w2 = np.zeros((16, 2), np.float32)
    w2[0] = [1.0, -1.0]
    model = {"field/table": table, "field/density_w1": w1, "field/density_w2": w2, "box": np.asarray(box),
             "config": np.array(json.dumps({"field": asdict(fc), "metres_per_unit": 1.0}))}
    model.update(grids or {})
    return model


def render(model: dict, camera: Camera, **cfg) -> dict:
    from pipeline.nerf.depth_renderer import DensityModel, DepthConfig, DepthRenderer

    return DepthRenderer(DensityModel.from_state(model), DepthConfig(**cfg), cell=0.01).render(camera)


def camera(eye, target, width=64, height=48, f=150.0) -> Camera:
    return Camera(width, height, f, f, width / 2 + 0.3, height / 2 - 0.2, look_at(eye, target))


def z_depth_of_points(cam: Camera, ray_t: np.ndarray) -> np.ndarray:
    """z-depth of the points at distance ray_t along each pixel's unit ray."""
    from pipeline.cameras import pixel_directions

    d = pixel_directions(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    return ray_t / np.linalg.norm(d, axis=-1)


def pixel_rays(cam: Camera):
    from pipeline.cameras import pixel_directions

    d = pixel_directions(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) @ cam.c2w[:3, :3].T
    return cam.c2w[:3, 3], d / np.linalg.norm(d, axis=-1, keepdims=True)


SLAB_TOP = 0.0537
OBLIQUE = camera((0.05, -0.08, 0.35), (0.0, 0.01, 0.04))


def slab_raw(points):
    """sigma = m at z = SLAB_TOP, e-fold per millimetre deeper."""
    return math.log(M) + 1000.0 * (SLAB_TOP - points[:, 2])


def slab_truth(cam: Camera) -> np.ndarray:
    o, d = pixel_rays(cam)
    t = (SLAB_TOP - o[2]) / d[..., 2]
    return z_depth_of_points(cam, t)


@pytest.mark.parametrize("step", [0.0005, 0.001, 0.0017, 0.002])
def test_threshold_depth_of_a_slab_is_exact_at_any_step(step):
    cam = OBLIQUE
    truth = slab_truth(cam)
    depth = render(analytic_model(slab_raw), cam, step=step)["threshold"]
    assert np.all(np.isfinite(depth))
    assert np.abs(depth - truth).max() < 5e-4
    # Without the refinement the first sample above m lies up to a step behind the surface.
    coarse = render(analytic_model(slab_raw), cam, step=step, refine=0)["threshold"]
    assert np.abs(coarse - truth).max() < 5e-4  # the step in log sigma alone is exact for a linear field


def test_threshold_depth_of_a_sphere():
    centre, radius = np.array([0.01, -0.02, 0.07]), 0.04

    def raw(points):
        return math.log(M) + 400.0 * (radius - np.linalg.norm(points - centre, axis=1))

    cam = camera((0.12, 0.1, 0.3), centre)
    o, d = pixel_rays(cam)
    oc = o - centre
    b = d @ oc
    disc = b ** 2 - (oc @ oc - radius ** 2)
    hit = disc > 0
    truth = np.where(hit, z_depth_of_points(cam, -b - np.sqrt(np.where(hit, disc, 0))), np.nan)
    model = analytic_model(raw)
    for step in (0.001, 0.002):
        depth = render(model, cam, step=step)["threshold"]
        assert hit.mean() > 0.3
        # every ray that meets the sphere finds it; a ray near the silhouette may pass inside the
        # shell where sigma never reaches m, as the field says
        inner = hit & (disc > 0.2 * radius ** 2)
        assert np.all(np.isfinite(depth[inner]))
        assert np.nanmax(np.abs(depth[inner] - truth[inner])) < 5e-4
        assert np.all(np.isnan(depth[~hit]))


def test_vanilla_and_median_depth_of_an_opaque_slab():
    def raw(points):  # from nothing to opaque within 0.2 mm of the top
        return np.clip(20000.0 * (SLAB_TOP - points[:, 2]), -60.0, 60.0)

    cam = OBLIQUE
    truth = slab_truth(cam)
    for step in (0.001, 0.002):
        out = render(analytic_model(raw, res=192), cam, step=step)
        assert np.all(out["opacity"] > 0.999)
        # NeRF's quadrature: the first sample past the surface takes all the weight, up to one step on
        for method in ("vanilla", "median"):
            error = out[method] - truth
            assert np.all((error > -3e-4) & (error < step + 3e-4)), method
        assert np.abs(out["threshold"] - truth).max() < 5e-4


def test_no_density_above_m_gives_nan_everywhere():
    model = analytic_model(lambda p: np.full(len(p), math.log(M) - 0.05))
    out = render(model, OBLIQUE)
    assert np.all(np.isnan(out["threshold"]))
    # the same field thresholded lower is a surface at the box's entry
    low = render(model, OBLIQUE, threshold=10.0)["threshold"]
    assert np.all(np.isfinite(low))


def test_thin_shell_is_not_culled_by_the_occupancy_grid():
    """A 2 mm shell above m inside cells the training's bitfield marked empty: the depth grid
    keeps it because its density estimate exceeds the culling floor."""
    top = 0.0805

    def raw(points):
        return np.where(np.abs(points[:, 2] - top) < 0.001, math.log(10 * M), -10.0)

    dims = (20, 20, 20)
    occupancy = np.zeros(dims, np.uint8)
    density_grid = np.zeros(dims, np.float32)
    density_grid[:, :, int((top - BOX[0, 2]) / 0.01)] = 10 * M
    cam = camera((0.0, 0.0, 0.4), (0.0, 0.0, 0.0))
    grids = {"occupancy": occupancy, "density_grid": density_grid}
    depth = render(analytic_model(raw, res=192, grids=grids), cam)["threshold"]
    o, d = pixel_rays(cam)
    truth = z_depth_of_points(cam, (top + 0.001 - o[2]) / d[..., 2])
    assert np.all(np.isfinite(depth))
    # trilinear interpolation smears the 2 mm shell's edge over one 1 mm vertex spacing
    assert np.abs(depth - truth).max() < 2.2e-3
    # the same grids without the density estimate cull it
    grids = {"occupancy": occupancy, "density_grid": np.zeros(dims, np.float32)}
    assert np.all(np.isnan(render(analytic_model(raw, res=192, grids=grids), cam)["threshold"]))


def test_threshold_is_per_metre():
    """A model in centimetres (sigma per cm) gives the same surface in metres."""
    scale = 100.0  # units per metre
    box_cm = BOX * scale

    def raw_cm(points_cm):  # the metre field's density per cm: sigma_m / 100
        return slab_raw(points_cm / scale) - math.log(scale)

    model = analytic_model(raw_cm, box=box_cm)
    model["config"] = np.array(json.dumps({**json.loads(str(model["config"])), "metres_per_unit": 1 / scale}))
    cam = OBLIQUE
    cam_cm = cam.with_pose(np.vstack([np.hstack([cam.c2w[:3, :3], scale * cam.c2w[:3, 3:]]), [0, 0, 0, 1]]))
    depth = render(model, cam_cm, step=0.001)["threshold"]
    assert np.abs(depth - slab_truth(cam)).max() < 5e-4


def test_bad_models_and_settings_are_refused():
    from pipeline.nerf.depth_renderer import DensityModel, DepthConfig, ModelError

    model = analytic_model(slab_raw, res=8)
    with pytest.raises(ModelError, match="field/table"):
        DensityModel.from_state({k: v for k, v in model.items() if k != "field/table"})
    broken = dict(model, **{"field/density_w1": np.zeros((3, 2), np.float32)})
    with pytest.raises(ModelError, match="density network"):
        DensityModel.from_state(broken)
    nan = dict(model, **{"field/table": np.full_like(model["field/table"], np.nan)})
    with pytest.raises(ModelError, match="NaN"):
        DensityModel.from_state(nan)
    for bad in ({"step": 0.003}, {"threshold": 0.0}, {"min_opacity": 0.0}, {"refine": -1}):
        with pytest.raises(ValueError):
            DepthConfig(**bad).check()


def test_threshold_only_pass_gives_the_full_pass_threshold():
    """The threshold-only kernel stops each ray at its first crossing; the crossing is the
    same as the full pass finds, through jumped-over empty cells (a sparse grid) or not."""
    from pipeline.nerf.depth_renderer import DensityModel, DepthConfig, DepthRenderer

    centre, radius = np.array([0.01, -0.02, 0.07]), 0.04

    def raw(points):  # a sphere's shell above m over a floor of density below it
        return math.log(M) + 400.0 * (radius - np.linalg.norm(points - centre, axis=1))

    dims = (20, 20, 20)
    grid = np.zeros(dims, np.float32)
    lo = ((centre - radius - BOX[0]) / 0.01).astype(int)
    hi = ((centre + radius - BOX[0]) / 0.01).astype(int) + 1
    grid[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = 10 * M  # the sphere's cells only: the rest jumped
    cam = camera((0.12, 0.1, 0.3), centre)
    for grids in ({}, {"occupancy": np.zeros(dims, np.uint8), "density_grid": grid}):
        renderer = DepthRenderer(DensityModel.from_state(analytic_model(raw, grids=grids)), DepthConfig(), cell=0.01)
        full = renderer.render(cam)
        only = renderer.render(cam, threshold_only=True)
        assert set(only) == {"threshold"}
        assert np.isfinite(full["threshold"]).mean() > 0.3
        np.testing.assert_array_equal(np.isnan(only["threshold"]), np.isnan(full["threshold"]))
        np.testing.assert_allclose(only["threshold"], full["threshold"], atol=1e-6, equal_nan=True)
    assert renderer.occupied_fraction < 0.1
