"""Swept-gripper collision checks (kernels/grasp/collision.py via pipeline/grasp/collision.py), on CPU."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.grasp.collision import GripperGeometry, check_grasps, depth_to_points, grasp_frames

G = GripperGeometry()
W = 0.04
INNER = W / 2 + G.clearance
FAR_TABLE = dict(table_height=-1.0)
TOP_DOWN = dict(closing=[1.0, 0.0, 0.0], approach=[0.0, 0.0, -1.0])


def top_down(points, centre=(0.0, 0.0, 0.05), **kw):
    kw = {**FAR_TABLE, **kw}
    return check_grasps(np.array([centre]), np.array([TOP_DOWN["closing"]]), np.array([TOP_DOWN["approach"]]),
                        np.array([W]), np.asarray(points, float).reshape(-1, 3), **kw)


@pytest.mark.parametrize("method", ["per_grasp", "pairs"])
def test_top_down_points(method):
    assert not top_down([], method=method).colliding[0]
    in_finger = top_down([[INNER + 0.005, 0.0, 0.05 + 0.02]], method=method)
    assert in_finger.colliding[0] and in_finger.point_hits[0] == 1 and not in_finger.table_hit[0]
    other_finger = top_down([[-(INNER + 0.005), 0.005, 0.05 + 0.001]], method=method)
    assert other_finger.colliding[0]
    clear_x = INNER + G.finger_thickness + 0.01
    assert not top_down([[clear_x, 0.0, 0.05 + 0.02]], method=method).colliding[0]
    assert not top_down([[0.0, 0.0, 0.05]], method=method).colliding[0]  # on the object, between the jaws
    assert not top_down([[INNER + 0.005, 0.0, 0.05 - 0.002]], method=method).colliding[0]  # below the tips
    assert top_down([[0.0, 0.0, 0.05 + 0.12]], method=method).colliding[0]  # palm's approach path
    assert not top_down([[0.0, 0.0, 0.05 + 0.0522 + 0.093 + 0.1 + 0.01]], method=method).colliding[0]
    assert top_down([[clear_x, 0.0, 0.05 + 0.02]], margin=0.011, method=method).colliding[0]


def test_counts_and_max_hits():
    pts = [[INNER + 0.005, 0.0, 0.06 + 0.01 * k] for k in range(5)] + [[0.0, 0.0, 0.05]]
    assert top_down(pts).point_hits[0] == 5
    assert top_down(pts, method="pairs").point_hits[0] == 5
    assert top_down(pts, max_hits=2).point_hits[0] == 2


def test_table():
    assert not top_down([], centre=(0.0, 0.0, 0.02), table_height=0.0).colliding[0]
    hit = top_down([], centre=(0.0, 0.0, 0.003), table_height=0.0)
    assert hit.colliding[0] and hit.table_hit[0] and hit.point_hits[0] == 0
    # fingertips 2 mm past the centre: 6 mm clears the 5 mm table offset, 4 mm does not
    assert not top_down([], centre=(0.0, 0.0, 0.006), table_height=0.0).colliding[0]
    assert top_down([], centre=(0.0, 0.0, 0.006), table_height=0.0,
                    geometry=GripperGeometry(fingertip_offset=0.002)).table_hit[0]


def test_rotated_frame():
    t = math.radians(30.0)
    closing = np.array([0.0, 1.0, 0.0])
    approach = np.array([math.sin(t), 0.0, -math.cos(t)])  # tilted 30 deg about y, still orthogonal to y
    x, y, z = (v[0] for v in grasp_frames(closing[None], approach[None]))
    R = np.stack([x, y, z], 1)
    centre = np.array([0.3, -0.2, 0.4])
    local = {"finger": [INNER + 0.005, 0.0, -0.02], "clear": [INNER + G.finger_thickness + 0.01, 0.0, -0.02],
             "between": [0.0, 0.0, 0.0], "palm_path": [0.0, 0.0, -0.12], "side": [0.0, 0.05, -0.1]}
    expect = {"finger": True, "clear": False, "between": False, "palm_path": True, "side": False}
    for name, q in local.items():
        p = centre + R @ np.array(q)
        r = check_grasps(centre[None], closing[None], approach[None], np.array([W]), p[None], **FAR_TABLE)
        assert bool(r.colliding[0]) == expect[name], name


def brute_force(c, a, d, w, pts, g, reach, step, margin, table_z):
    """Dex-Net style: box tests at every sweep step (positions reach, reach - step, ..., 0)."""
    x, y, z = (v[0] for v in grasp_frames(a[None], d[None]))
    R = np.stack([x, y, z], 1)
    inner, tip = w / 2 + g.clearance, g.fingertip_offset
    base = tip - g.finger_length
    boxes = [(np.array([inner, -g.finger_width / 2, base]), np.array([inner + g.finger_thickness, g.finger_width / 2, tip])),
             (np.array([-inner - g.finger_thickness, -g.finger_width / 2, base]), np.array([-inner, g.finger_width / 2, tip])),
             (np.array([-g.palm_x / 2, -g.palm_y / 2, base - g.palm_depth]), np.array([g.palm_x / 2, g.palm_y / 2, base]))]
    q = (pts - c) @ R
    hit = np.zeros(len(pts), bool)
    low = np.inf
    for s in np.append(np.arange(reach, 0.0, -step), 0.0):
        shift = np.array([0.0, 0.0, -s])
        for lo, hi in boxes:
            hit |= np.all((q >= lo + shift - margin) & (q <= hi + shift + margin), axis=1)
            corners = np.array([[u, v, t] for u in (lo[0], hi[0]) for v in (lo[1], hi[1]) for t in (lo[2], hi[2])])
            low = min(low, ((corners + shift) @ R.T + c)[:, 2].min())
    return int(hit.sum()), low < table_z


@pytest.mark.parametrize("method", ["per_grasp", "pairs"])
def test_matches_stepped_sweep(method):
    rng = np.random.default_rng(0)
    n = 40
    c = rng.uniform([-0.05, -0.05, 0.0], [0.05, 0.05, 0.12], (n, 3))
    d = rng.normal(size=(n, 3)) + [0.0, 0.0, -2.0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a = np.cross(d, rng.normal(size=(n, 3)))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    w = rng.uniform(0.0, 0.05, n)
    pts = rng.uniform([-0.15, -0.15, 0.0], [0.15, 0.15, 0.3], (400, 3))
    r = check_grasps(c, a, d, w, pts, approach_distance=0.1, margin=0.002, method=method)
    for i in range(n):
        hits, table = brute_force(c[i], a[i], d[i], w[i], pts.astype(np.float32).astype(float), G, 0.1, 0.005,
                                  0.002, 0.005)
        assert int(r.point_hits[i]) == hits, i
        assert bool(r.table_hit[i]) == table, i
    assert 0 < (r.point_hits > 0).sum() < n and 0 < r.table_hit.sum() < n  # a mix of outcomes


def test_depth_to_points():
    h, w, f = 40, 60, 50.0
    depth = np.full((h, w), 0.7, np.float32)
    depth[3, 7] = np.nan
    depth[10, 11] = 0.0
    c2w = np.eye(4)
    c2w[2, 3] = 0.7
    pts = depth_to_points(depth, f, f, w / 2, h / 2, c2w)
    assert pts.shape == (h * w - 2, 3) and pts.dtype == np.float32
    full = depth_to_points(np.full((h, w), 0.7), f, f, w / 2, h / 2, c2w)
    assert np.allclose(full[:, 2], 0.0, atol=1e-6)
    assert np.allclose(full[:, :2].mean(0), 0.0, atol=1e-6)
    assert np.isclose(full[:, 0].min(), -full[:, 0].max()) and np.isclose(full[:, 1].min(), -full[:, 1].max())
    assert np.isclose(full[:, 0].max(), (w - 0.5 - w / 2) / f * 0.7, atol=1e-6)
    # row 0 is the top of the image: +y with OpenGL axes and an identity rotation
    assert full[0, 1] > 0 and full[-1, 1] < 0
    assert depth_to_points(depth, f, f, w / 2, h / 2, c2w, stride=4).shape == (h // 4 * (w // 4), 3)


def test_gripper_boxes_are_the_boxes_the_kernel_checks():
    """The boxes drawn in Rerun (gripper_boxes) against the kernel: each box's centre collides;
    a point just past a finger's outer face, at the finger's own height, does not."""
    from pipeline.grasp.collision import gripper_boxes

    rng = np.random.default_rng(3)
    n = 6
    centres = rng.uniform(-0.1, 0.1, (n, 3)) + [0, 0, 0.5]
    approach = rng.normal(size=(n, 3)) * 0.3 + [0, 0, -1]
    closing = np.cross(approach, rng.normal(size=(n, 3)))
    boxes, halves = gripper_boxes(centres, closing, approach, W, G)
    x, _, _ = grasp_frames(closing, approach)
    for k in range(n):
        for b in range(3):
            hit = check_grasps(centres[k], closing[k], approach[k], W, boxes[k, b][None], G, table_height=-1)
            assert hit.colliding[0], (k, b)
        outside = boxes[k, 0] + (halves[0, 0] + 0.001) * x[k]
        assert not check_grasps(centres[k], closing[k], approach[k], W, outside[None], G, table_height=-1).colliding[0]
