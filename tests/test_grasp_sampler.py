"""The depth-image grasp sampler on analytic depth images of a box and a cylinder, seen from
above, and Dex-Net's inpainting."""

import numpy as np
import pytest

from pipeline.cameras import Camera
from pipeline.grasp.inpaint import inpaint_depth
from pipeline.grasp.sampler import SamplerConfig, deproject, jaw_contacts, sample_antipodal

W, H, F = 516, 386, 552.5
TABLE = 0.7


def top_camera() -> Camera:
    c2w = np.eye(4)
    c2w[2, 3] = TABLE  # looks down -z at the table (z = 0)
    return Camera(W, H, F, F, W / 2, H / 2, c2w)


def table_xy(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = np.mgrid[0:H, 0:W]
    uv = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], 1)
    p = deproject(cam, uv, np.full(len(uv), TABLE))
    return p[:, 0].reshape(H, W), p[:, 1].reshape(H, W)


def box_depth(cam, half=(0.015, 0.02), height=0.05):
    x, y = table_xy(cam)
    # The top face's pixels at its own depth: x, y scale with depth, so test at the top's depth.
    s = (TABLE - height) / TABLE
    inside = (np.abs(x * s) < half[0]) & (np.abs(y * s) < half[1])
    return np.where(inside, TABLE - height, TABLE).astype(np.float32)


def cylinder_depth(cam, radius=0.02, height=0.06):
    x, y = table_xy(cam)
    s = (TABLE - height) / TABLE
    inside = np.hypot(x * s, y * s) < radius
    return np.where(inside, TABLE - height, TABLE).astype(np.float32)


def sample(depth, cam, n=60):
    cfg = SamplerConfig()
    g = sample_antipodal(depth, cam, cfg, n, np.random.default_rng(0))
    assert len(g) > 0
    return g, jaw_contacts(depth, cam, g, cfg.gripper_width)


def test_box_contacts_lie_on_opposite_faces():
    cam = top_camera()
    half = (0.015, 0.02)
    g, c = sample(box_depth(cam, half), cam)
    # Sampled grasps need not all be good (pairs on the table side of an edge put the fingertips
    # under the table: no contact); those with contacts must hold the box by opposite faces.
    assert c.found.mean() > 0.5
    for p1, p2, n1, n2 in zip(c.p1[c.found], c.p2[c.found], c.n1[c.found], c.n2[c.found]):
        # Which pair of faces: the one the contact line crosses (x faces or y faces).
        k = int(np.argmax(np.abs(p2[:2] - p1[:2])))
        assert abs(abs(p1[k]) - half[k]) < 0.003 and abs(abs(p2[k]) - half[k]) < 0.003
        assert np.sign(p1[k]) == -np.sign(p2[k])
        # Inward normals point into the box, across the line between the contacts.
        assert n1[k] * np.sign(p1[k]) < -0.9 and n2[k] * np.sign(p2[k]) < -0.9
    # Fingertips go 1.5-5 cm past the top (at z-depth 0.65 m).
    assert ((g.depth[c.found] > 0.65 + 0.0149) & (g.depth[c.found] < 0.65 + 0.0501)).all()


def test_cylinder_contacts_are_diametrically_opposite():
    cam = top_camera()
    r = 0.02
    _, c = sample(cylinder_depth(cam, r), cam)
    assert c.found.mean() > 0.5
    for p1, p2 in zip(c.p1[c.found], c.p2[c.found]):
        assert abs(np.hypot(*p1[:2]) - r) < 0.003 and abs(np.hypot(*p2[:2]) - r) < 0.003
        # Opposite sides: the angle between the radii is close to 180 degrees (within the
        # friction cone of mu = 1 they may be up to 90 degrees off; Dex-Net's pairs mostly are not).
        assert np.dot(p1[:2], p2[:2]) / (r * r) < -0.5


def test_flat_table_gives_no_grasp():
    cam = top_camera()
    g = sample_antipodal(np.full((H, W), TABLE, np.float32), cam, SamplerConfig(), 10, np.random.default_rng(0))
    assert len(g) == 0


def test_inpainting_fills_holes_from_their_surroundings():
    depth = np.full((40, 60), 0.7, np.float32)
    depth[:, 30:] = 0.6
    holes = depth.copy()
    holes[10:14, 5:9] = np.nan  # inside the 0.7 region
    holes[20:23, 50:55] = 0.0  # inside the 0.6 region
    out = inpaint_depth(holes)
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[10:14, 5:9], 0.7, atol=1e-6)
    np.testing.assert_allclose(out[20:23, 50:55], 0.6, atol=1e-6)
    np.testing.assert_array_equal(out[np.isfinite(holes) & (holes > 0)], holes[np.isfinite(holes) & (holes > 0)])
    with pytest.raises(ValueError, match="no valid pixel"):
        inpaint_depth(np.full((4, 4), np.nan))


@pytest.mark.parametrize("height", [0.012, 0.018, 0.03, 0.06])
def test_grasp_depths_stop_at_the_floor(height):
    # Dex-Net's depths, 15-50 mm past the top, put the fingertips of every grasp on a box under
    # 2 cm into the table. With a floor they stop 5 mm over it, and a box that leaves room keeps
    # Dex-Net's range.
    cam, cfg = top_camera(), SamplerConfig()
    depth = box_depth(cam, (0.015, 0.02), height)
    floor = 0.005
    free = sample_antipodal(depth, cam, cfg, 300, np.random.default_rng(0))
    if height < 0.02:
        assert (TABLE - free.depth < floor).all()  # fingertip heights over the table
    g = sample_antipodal(depth, cam, cfg, 300, np.random.default_rng(0), floor=floor)
    tips = TABLE - g.depth
    assert len(g) > 0 and (tips >= floor - 1e-9).all()
    below_top = height - tips
    on_box = np.abs(deproject(cam, g.centre, g.depth)[:, :2]).max(1) < 0.01  # centred on the box
    # Dex-Net's 15 mm past the top at least, or half-way down to the floor where there is less room.
    assert (below_top[on_box] >= min(cfg.min_depth_offset, (height - floor) / 2) - 1e-6).all()
    assert (tips[on_box] > floor + 1e-3).any()  # spread over the room, not all at the floor
    c = jaw_contacts(depth, cam, g, cfg.gripper_width)
    assert c.found[on_box].mean() > 0.5
