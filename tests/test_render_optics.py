"""The ray tracer's physics against closed-form answers."""

import math

import numpy as np
import pytest
import trimesh

from pipeline.cameras import Camera, look_at
from pipeline.scenes import board as B, lights as L
from pipeline.scenes.objects import GLASS
from pipeline.scenes.renderer import PlacedObject, SceneRenderer, init_warp

N = 1.45


@pytest.fixture(scope="module")
def wp():
    init_warp()
    import warp

    return warp


def _fresnel(wp, cos_values, eta):
    from optics_kernels import fresnel_kernel

    c = wp.array(np.asarray(cos_values, np.float32), dtype=float, device="cpu")
    out = wp.zeros(len(cos_values), dtype=float, device="cpu")
    wp.launch(fresnel_kernel, len(cos_values), inputs=[c, float(eta), out], device="cpu")
    return out.numpy()


def test_reflectance_at_normal_incidence(wp):
    expected = ((N - 1) / (N + 1)) ** 2
    assert abs(expected - 0.0337) < 5e-5
    r_in, r_out = _fresnel(wp, [1.0, 1.0], 1 / N)[0], _fresnel(wp, [1.0], N)[0]
    assert r_in == pytest.approx(expected, rel=1e-5) and r_out == pytest.approx(expected, rel=1e-5)


def test_fresnel_matches_the_textbook_formula_at_oblique_angles(wp):
    angles = np.radians([10, 30, 50, 70, 85])
    got = _fresnel(wp, np.cos(angles), 1 / N)
    for a, r in zip(angles, got):
        t = math.asin(math.sin(a) / N)
        rs = (math.cos(a) - N * math.cos(t)) / (math.cos(a) + N * math.cos(t))
        rp = (N * math.cos(a) - math.cos(t)) / (N * math.cos(a) + math.cos(t))
        assert r == pytest.approx((rs * rs + rp * rp) / 2, abs=1e-6)


def test_total_internal_reflection_past_the_critical_angle(wp):
    critical = math.asin(1 / N)  # 43.6 degrees
    inside = np.cos([critical - 0.01, critical + 0.01, critical + 0.3])
    r = _fresnel(wp, inside, N)
    assert r[0] < 1.0 and r[1] == 1.0 and r[2] == 1.0


def test_refraction_obeys_snell(wp):
    from optics_kernels import refract_kernel

    angles = np.radians([0, 15, 40, 60])
    d = np.stack([np.sin(angles), np.zeros_like(angles), -np.cos(angles)], 1)
    dw = wp.array(d.astype(np.float32), dtype=wp.vec3, device="cpu")
    out = wp.zeros(len(d), dtype=wp.vec3, device="cpu")
    wp.launch(refract_kernel, len(d), inputs=[dw, wp.vec3(0.0, 0.0, 1.0), 1 / N, out], device="cpu")
    t = out.numpy()
    np.testing.assert_allclose(np.hypot(t[:, 0], t[:, 1]), np.sin(angles) / N, atol=1e-6)
    assert (t[:, 2] < 0).all()


def _renderer(mesh):
    return SceneRenderer([PlacedObject("probe", mesh, np.eye(4), GLASS, 0.1)], B.make_board(px_per_m=100),
                         L.single(), device="cpu")


def test_ray_through_the_centre_of_a_glass_sphere_leaves_undeviated():
    centre = np.array([0.0, 0.0, 0.2])
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    sphere.apply_translation(centre)
    r = _renderer(sphere)
    # Aim along face normals: those rays meet the faceted sphere head-on, as every ray through
    # a true sphere's centre does.
    normals = sphere.face_normals[::97]
    origins = centre + 0.5 * normals
    out_o, out_d, count = r.refraction_path(origins, -normals)
    assert (count == 2).all()
    np.testing.assert_allclose(out_d, -normals, atol=1e-5)
    # It leaves on the far side, through the point opposite where it entered.
    np.testing.assert_allclose(np.linalg.norm(out_o - centre, axis=1), 0.05, atol=1e-3)


def test_oblique_ray_through_a_slab_leaves_parallel_and_shifted():
    thickness = 0.02
    slab = trimesh.creation.box(extents=(0.3, 0.3, thickness))
    slab.apply_translation((0, 0, 0.1))
    r = _renderer(slab)
    a = math.radians(35)
    d = np.array([[math.sin(a), 0.0, -math.cos(a)]])
    o = np.array([[-0.2 * math.tan(a), 0.0, 0.3]])  # meets the top face near x = 0
    out_o, out_d, count = r.refraction_path(o, d)
    assert count[0] == 2
    np.testing.assert_allclose(out_d[0], d[0], atol=1e-5)
    t = math.asin(math.sin(a) / N)
    shift = thickness * math.sin(a - t) / math.cos(t)  # the textbook lateral displacement
    # The exit line is parallel to the incident one, at this perpendicular distance (to within
    # the 20 um surface offset the tracer steps off each interface by, twice).
    assert np.linalg.norm(np.cross(out_o[0] - o[0], d[0])) == pytest.approx(shift, abs=4e-5)


@pytest.mark.parametrize("tilt_deg", [0.0, 25.0])
def test_ground_truth_depth_of_the_table_plane_is_exact(tilt_deg):
    height = 0.7
    r = SceneRenderer([], B.make_board(px_per_m=100), L.single(), device="cpu")
    target = (height * math.tan(math.radians(tilt_deg)), 0.0, 0.0)
    cam = Camera(64, 48, 60.0, 60.0, 32.0, 24.0, look_at((0, 0, height), target))
    first, opaque, ids = r.ground_truth(cam)
    rows, cols = np.mgrid[0:48, 0:64]
    dirs = np.stack([(cols + 0.5 - 32) / 60, -(rows + 0.5 - 24) / 60, -np.ones_like(rows, float)], -1)
    world = dirs @ cam.c2w[:3, :3].T
    # `dirs` have unit length along the optical axis, so the scale that takes a ray to the
    # table is its z-depth.
    expected = height / -world[..., 2]
    np.testing.assert_allclose(first, expected, atol=1e-5)
    np.testing.assert_array_equal(first, opaque)
    assert (ids == 0).all()


@pytest.mark.slow
def test_the_same_kernels_compile_for_cuda(wp, tmp_path):
    """No GPU here, but Warp's NVRTC builds the very kernels the CPU runs for an H100 (sm_90)."""
    import kernels.render.pathtrace
    import kernels.render.probes

    for module in (kernels.render.pathtrace, kernels.render.probes):
        files = wp.compile_aot_module(module, arch=90, module_dir=tmp_path, use_ptx=True)
        assert len(files) == 1 and files[0].suffix == ".ptx"
        text = files[0].read_text()
        assert ".entry" in text and ".target sm_90" in text
