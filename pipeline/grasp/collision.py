"""Collision checks for parallel-jaw grasps: the gripper swept along its approach against a scene
point cloud and the table plane (Dex-Net's checks), all grasps in one Warp launch.

A grasp is a centre c (3,), a unit closing axis a (the jaws close along it), a unit approach
direction d (the way the gripper moves; (0, 0, -1) for top-down) and an opening width w (metres).
Grasp frame: x = a, z = d, y = z cross x. The gripper approaches from `approach_distance` back
along -d to the grasp pose. Dex-Net steps that sweep (every 5 mm); the union of box positions
stepped that finely is the continuously swept box whenever the step is no longer than the boxes
along z (42.8 mm here), which is what the kernel tests exactly, with no loop over steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.cameras import pixel_directions
from pipeline.engine.params import NonNegativeFloat, PositiveFloat


@dataclass
class GripperGeometry:
    """ABB YuMi smart gripper as three boxes (metres); defaults from its data sheet."""

    finger_thickness: PositiveFloat = 0.0109
    """Each finger's size along the closing axis (outward from its inner face)."""
    finger_width: PositiveFloat = 0.0212
    """Each finger's size along y (perpendicular to closing and approach axes)."""
    finger_length: PositiveFloat = 0.0428
    """Each finger's size along the approach axis, from its tip back to the palm: the YuMi's
    finger is 52.2 mm long, but its last 9.4 mm sit inside the gripper base (finger joints at
    83.7 mm, base 93.1 mm deep), which the palm box covers."""
    palm_x: PositiveFloat = 0.083
    """Palm size along the closing axis."""
    palm_y: PositiveFloat = 0.069
    """Palm size along y."""
    palm_depth: PositiveFloat = 0.093
    """Palm size along the approach axis, from the finger roots further back."""
    clearance: NonNegativeFloat = 0.0
    """Gap between the object-facing (inner) face of each finger and the nominal jaw opening:
    inner faces sit at +-(width / 2 + clearance) along the closing axis. The YuMi opens to
    exactly its 50 mm width, so 0 checks the fingers where they are (the execute stage's
    simulated gripper); a positive value checks them further out than they are."""
    fingertip_offset: float = 0.0
    """Fingertip depth past the grasp centre along the approach direction (0: tips at the centre)."""


@dataclass
class CollisionResult:
    """Per-grasp outcomes, each of shape (n_grasps,)."""

    colliding: np.ndarray
    """bool: point_hits > 0 or table_hit."""
    point_hits: np.ndarray
    """int32: scene points inside the swept fingers or palm (capped at max_hits when given)."""
    table_hit: np.ndarray
    """bool: a box corner at the grasp or approach start pose is below the table plane."""


def grasp_frames(closing: np.ndarray, approach: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, z) axes, each (n, 3): z = normalised approach, x = closing made orthogonal to z, y = z x x."""
    z = np.asarray(approach, np.float64).reshape(-1, 3)
    z = z / np.linalg.norm(z, axis=1, keepdims=True)
    x = np.asarray(closing, np.float64).reshape(-1, 3)
    x = x - np.sum(x * z, axis=1, keepdims=True) * z
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    if np.any(norm < 1e-6):
        raise ValueError("a closing axis is parallel to its approach direction")
    x = x / norm
    return x, np.cross(z, x), z


def gripper_boxes(centres: np.ndarray, closing: np.ndarray, approach: np.ndarray, width: float,
                  geometry: GripperGeometry | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The gripper at n grasp poses, open to `width`, as the boxes the kernel checks: centres
    (n, 3, 3) (fingers 1 and 2, then the palm) and half sizes (3, 3) in the grasp frame (x
    closing, y = z cross x, z approach; see grasp_frames). The fingertips reach the grasp centre
    plus fingertip_offset along the approach; the palm sits behind the fingers."""
    g = geometry or GripperGeometry()
    x, _, z = grasp_frames(closing, approach)
    centres = np.asarray(centres, np.float64).reshape(-1, 3)
    side = width / 2 + g.clearance + g.finger_thickness / 2
    finger_back = g.finger_length / 2 - g.fingertip_offset  # finger centre behind the centre
    palm_back = g.finger_length + g.palm_depth / 2 - g.fingertip_offset
    boxes = np.stack([centres + side * x - finger_back * z, centres - side * x - finger_back * z,
                      centres - palm_back * z], 1)
    halves = 0.5 * np.array([[g.finger_thickness, g.finger_width, g.finger_length]] * 2
                            + [[g.palm_x, g.palm_y, g.palm_depth]])
    return boxes, halves


def check_grasps(centres: np.ndarray, closing: np.ndarray, approach: np.ndarray, widths: np.ndarray,
                 points: np.ndarray, geometry: GripperGeometry | None = None, *,
                 approach_distance: float = 0.10, margin: float = 0.0, table_height: float = 0.0,
                 table_offset: float = 0.005, max_hits: int = 0, method: str = "auto",
                 device: str = "cpu") -> CollisionResult:
    """Collision-check n grasps against a point cloud and the table plane z = table_height + table_offset.

    centres, closing, approach: (n, 3) world; widths: (n,) opening widths (m); points: (m, 3) world.
    margin inflates every box for the point test. max_hits > 0 stops counting a grasp's points there
    (faster when only `colliding` matters). method: "per_grasp" (a thread per grasp looping over the
    points; fastest on CPU), "pairs" (a thread per grasp-point pair; for GPUs) or "auto" (per_grasp on
    CPU, pairs elsewhere unless max_hits > 0).
    """
    import warp as wp

    from kernels.grasp.collision import point_hits_pairs, point_hits_per_grasp, table_hits

    g = geometry or GripperGeometry()
    centres = np.asarray(centres, np.float64).reshape(-1, 3)
    n = len(centres)
    widths = np.broadcast_to(np.asarray(widths, np.float32), (n,))
    x, y, z = grasp_frames(np.broadcast_to(closing, (n, 3)), np.broadcast_to(approach, (n, 3)))
    pts = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
    if method == "auto":
        method = "per_grasp" if str(device).startswith("cpu") or max_hits > 0 else "pairs"
    if method not in ("per_grasp", "pairs"):
        raise ValueError(f"unknown method {method!r}")
    if n == 0:
        e = np.zeros(0, bool)
        return CollisionResult(e, np.zeros(0, np.int32), e.copy())

    def vec3s(a):
        return wp.array(np.ascontiguousarray(a, np.float32), dtype=wp.vec3, device=device)

    frame = [vec3s(centres), vec3s(x), vec3s(y), vec3s(z), wp.array(widths, dtype=wp.float32, device=device)]
    dims = [float(g.clearance), float(g.finger_thickness), float(g.finger_width), float(g.finger_length),
            float(g.fingertip_offset), float(g.palm_x), float(g.palm_y), float(g.palm_depth),
            float(approach_distance)]
    hits = wp.zeros(n, dtype=wp.int32, device=device)
    if len(pts):
        cloud = vec3s(pts)
        if method == "per_grasp":
            wp.launch(point_hits_per_grasp, dim=n, device=device,
                      inputs=[*frame, cloud, *dims, float(margin), int(max_hits), hits])
        else:
            wp.launch(point_hits_pairs, dim=(n, len(pts)), device=device,
                      inputs=[*frame, cloud, *dims, float(margin), hits])
    table = wp.zeros(n, dtype=wp.int32, device=device)
    wp.launch(table_hits, dim=n, device=device,
              inputs=[*frame, *dims, float(table_height + table_offset), table])
    point_hits = hits.numpy()
    if method == "pairs" and max_hits > 0:
        point_hits = np.minimum(point_hits, max_hits)
    table_hit = table.numpy() != 0
    return CollisionResult(colliding=(point_hits > 0) | table_hit, point_hits=point_hits, table_hit=table_hit)


def depth_to_points(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float, c2w: np.ndarray,
                    stride: int = 1) -> np.ndarray:
    """(n, 3) float32 world points from an (h, w) z-depth image (metres; NaN or <= 0 = hole).

    c2w: (4, 4) camera-to-world, OpenGL axes (x right, y up, looking down -z); pixel (u, v) at depth
    Z is the camera-frame point ((u + 0.5 - cx) / fx * Z, -(v + 0.5 - cy) / fy * Z, -Z).
    stride keeps every stride-th pixel along each image axis, starting from (0, 0).
    """
    depth = np.asarray(depth)
    h, w = depth.shape
    dirs = pixel_directions(w, h, fx, fy, cx, cy)[::stride, ::stride].reshape(-1, 3)
    zs = depth[::stride, ::stride].reshape(-1).astype(np.float64)
    keep = np.isfinite(zs) & (zs > 0)
    cam = dirs[keep] * zs[keep, None]
    c2w = np.asarray(c2w, np.float64)
    return (cam @ c2w[:3, :3].T + c2w[:3, 3]).astype(np.float32)
