"""Host side of the Warp ray tracer: uploads a placed scene and launches the kernels in
kernels/render/ for colour images, ground truth and the depth sensor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from pipeline.cameras import Camera
from pipeline.scenes.board import Board
from pipeline.scenes.lights import Panel
from pipeline.scenes.objects import Material


@dataclass
class PlacedObject:
    name: str
    mesh: trimesh.Trimesh
    """In the object frame."""
    pose: np.ndarray
    """(4, 4) object-to-world."""
    material: Material
    mass: float

    def world_mesh(self) -> trimesh.Trimesh:
        m = self.mesh.copy()
        m.apply_transform(self.pose)
        return m


@dataclass
class SensorModel:
    """A structured-light depth camera's behaviour on glass (see kernels/render/probes.py)."""

    projector_baseline: float = 0.1
    """Projector offset along the camera's x axis, metres."""
    grazing_deg: float = 75.0
    """No depth where the ray meets glass more obliquely than this (angle from the normal)."""
    highlight_radiance: float = 2.0
    """No depth where the Fresnel-weighted light radiance seen in a glass reflection exceeds this."""
    min_range: float = 0.3
    max_range: float = 1.6
    noise_sigma: float = 0.0003
    """Depth noise, metres."""


def resolve_device(device: str) -> str:
    import warp as wp

    if device == "auto":
        return "cuda" if wp.get_cuda_device_count() > 0 else "cpu"
    if device == "cuda" and wp.get_cuda_device_count() == 0:
        raise RuntimeError("device 'cuda' was asked for, but Warp finds no CUDA device")
    return device


def init_warp() -> None:
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()


def srgb8(linear: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """Linear radiance -> 8-bit sRGB (IEC 61966-2-1 transfer curve), clipped."""
    x = np.clip(linear * exposure, 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255.0).astype(np.uint8)


def view_seed(seed: int, view: int) -> int:
    """The render-noise seed of one view of a scene whose seed is `seed`: the scene stage and a
    capture of the same pile again draw the same noise for the same view."""
    return (seed * 1_000_003 + view * 7919 + 17) % (2**31 - 1)


class SceneRenderer:
    def __init__(self, objects: list[PlacedObject], board: Board, lights: list[Panel], table_half: float = 1.5,
                 env_scale: float = 0.25, device: str = "cpu"):
        init_warp()
        import warp as wp

        from kernels.render.scene import MAT_DIELECTRIC, MAT_DIFFUSE, Scene

        self.wp = wp
        self.device = resolve_device(device)
        dev = self.device
        s = Scene()
        if objects:
            verts, faces, face_obj = [], [], []
            offset = 0
            for k, obj in enumerate(objects):
                m = obj.world_mesh()
                verts.append(m.vertices)
                faces.append(m.faces + offset)
                face_obj.append(np.full(len(m.faces), k, np.int32))
                offset += len(m.vertices)
            self._points = wp.array(np.concatenate(verts).astype(np.float32), dtype=wp.vec3, device=dev)
            self._indices = wp.array(np.concatenate(faces).astype(np.int32).ravel(), dtype=wp.int32, device=dev)
            self._mesh = wp.Mesh(points=self._points, indices=self._indices)
            s.mesh = self._mesh.id
            s.has_mesh = 1
            s.face_object = wp.array(np.concatenate(face_obj), dtype=wp.int32, device=dev)
        else:
            s.mesh = 0
            s.has_mesh = 0
            s.face_object = wp.zeros(1, dtype=wp.int32, device=dev)
        mats = [o.material for o in objects] or [Material("diffuse")]
        s.obj_material = wp.array([MAT_DIELECTRIC if m.kind == "dielectric" else MAT_DIFFUSE for m in mats],
                                  dtype=wp.int32, device=dev)
        s.obj_ior = wp.array([m.ior for m in mats], dtype=wp.float32, device=dev)
        s.obj_color = wp.array(np.array([m.color for m in mats], np.float32), dtype=wp.vec3, device=dev)
        s.obj_checker = wp.array([m.checker for m in mats], dtype=wp.float32, device=dev)
        s.table_half = wp.vec2(table_half, table_half)
        s.board_tex = wp.array(board.texture.astype(np.float32), dtype=wp.vec3, device=dev)
        s.board_min = wp.vec2(*board.origin)
        s.board_size = wp.vec2(*board.size)
        if not lights:
            raise ValueError("a scene needs at least one light")
        s.light_center = wp.array(np.array([l.center for l in lights], np.float32), dtype=wp.vec3, device=dev)
        s.light_u = wp.array(np.array([l.u for l in lights], np.float32), dtype=wp.vec3, device=dev)
        s.light_v = wp.array(np.array([l.v for l in lights], np.float32), dtype=wp.vec3, device=dev)
        s.light_radiance = wp.array(np.array([l.radiance for l in lights], np.float32), dtype=wp.vec3, device=dev)
        power = np.array([l.radiance.mean() * l.area for l in lights])
        s.light_cdf = wp.array(np.cumsum(power / power.sum()).astype(np.float32), dtype=wp.float32, device=dev)
        s.n_lights = len(lights)
        s.env_scale = env_scale
        self.scene = s

    def _camera_args(self, cam: Camera) -> list:
        wp = self.wp
        return [wp.mat44(*np.asarray(cam.c2w, np.float32).ravel()), float(cam.fx), float(cam.fy),
                float(cam.cx), float(cam.cy), int(cam.width)]

    def render(self, cam: Camera, spp: int = 4, max_bounces: int = 8, max_diffuse: int = 1, light_samples: int = 4,
               seed: int = 0) -> np.ndarray:
        """(H, W, 3) float32 linear radiance."""
        from kernels.render.pathtrace import render_view

        wp = self.wp
        n = cam.width * cam.height
        out = wp.zeros(n, dtype=wp.vec3, device=self.device)
        wp.launch(render_view, dim=n, device=self.device,
                  inputs=[self.scene, *self._camera_args(cam), int(spp), int(max_bounces), int(max_diffuse),
                          int(light_samples), int(seed), out])
        return out.numpy().reshape(cam.height, cam.width, 3)

    def ground_truth(self, cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(first-surface z-depth, first-opaque-surface z-depth, object ids), each (H, W)."""
        from kernels.render.probes import ground_truth

        wp = self.wp
        n = cam.width * cam.height
        first = wp.zeros(n, dtype=wp.float32, device=self.device)
        opaque = wp.zeros(n, dtype=wp.float32, device=self.device)
        ids = wp.zeros(n, dtype=wp.int32, device=self.device)
        wp.launch(ground_truth, dim=n, device=self.device, inputs=[self.scene, *self._camera_args(cam), first, opaque, ids])
        shape = (cam.height, cam.width)
        return first.numpy().reshape(shape), opaque.numpy().reshape(shape), ids.numpy().reshape(shape)

    def sensor(self, cam: Camera, model: SensorModel, seed: int = 0) -> np.ndarray:
        """(H, W) float32 z-depth as a structured-light camera reports it; NaN for no return."""
        from kernels.render.probes import structured_light

        wp = self.wp
        n = cam.width * cam.height
        depth = wp.zeros(n, dtype=wp.float32, device=self.device)
        projector = cam.position + model.projector_baseline * cam.c2w[:3, 0]
        wp.launch(structured_light, dim=n, device=self.device,
                  inputs=[self.scene, *self._camera_args(cam), wp.vec3(*projector.astype(np.float32)),
                          float(np.cos(np.radians(model.grazing_deg))), float(model.highlight_radiance),
                          float(model.min_range), float(model.max_range), float(model.noise_sigma), int(seed), depth])
        return depth.numpy().reshape(cam.height, cam.width)

    def refraction_path(self, origins: np.ndarray, dirs: np.ndarray, max_interfaces: int = 16):
        """(last points, directions, interface counts) of rays followed on the refracted branch
        through the objects (see kernels/render/probes.py)."""
        from kernels.render.probes import refraction_path

        wp = self.wp
        n = len(origins)
        o = wp.array(np.asarray(origins, np.float32), dtype=wp.vec3, device=self.device)
        d = wp.array(np.asarray(dirs, np.float32), dtype=wp.vec3, device=self.device)
        out_o = wp.zeros(n, dtype=wp.vec3, device=self.device)
        out_d = wp.zeros(n, dtype=wp.vec3, device=self.device)
        count = wp.zeros(n, dtype=wp.int32, device=self.device)
        wp.launch(refraction_path, dim=n, device=self.device,
                  inputs=[self.scene, o, d, int(max_interfaces), out_o, out_d, count])
        return out_o.numpy(), out_d.numpy(), count.numpy()
