"""The object library: glassware as solids with wall thickness (surfaces of revolution), stand-ins
for Dex-NeRF's singulated Dex-Net objects and its physical ones, and any mesh file trimesh loads.

Every mesh is in metres, in its object frame: resting upright with its lowest point at z = 0
and its axis (or its footprint's centre) on x = y = 0. Each has at least one grasp narrower
than the YuMi gripper's 50 mm opening (a stem, a neck, a body under 50 mm, an arm).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh

SECTIONS = 48
"""Facets around a surface of revolution."""


@dataclass(frozen=True)
class Material:
    kind: str
    """'dielectric' (glass, clear plastic) or 'diffuse' (opaque)."""
    ior: float = 1.0
    color: tuple[float, float, float] = (0.8, 0.8, 0.8)
    """Linear-RGB albedo of a diffuse material."""
    checker: float = 0.0
    """Size in metres of a checker texture on a diffuse material (0: plain)."""
    density: float = 1000.0
    """kg/m^3, for the object's mass."""
    friction: float = 0.6
    """Coulomb friction coefficient of its surface (pybullet multiplies the coefficients of the
    two bodies in contact: the table's and the gripper fingers' are their own)."""


GLASS = Material("dielectric", ior=1.45, density=2500.0)
"""Index of refraction 1.45, as in the paper's Blender scenes."""
PLASTIC = Material("dielectric", ior=1.49, density=1190.0)
"""Clear acrylic."""


def diffuse(color=(0.8, 0.8, 0.8), checker: float = 0.0, density: float = 800.0) -> Material:
    return Material("diffuse", color=tuple(float(c) for c in color), checker=checker, density=density)


def revolve(profile: list[tuple[float, float]]) -> trimesh.Trimesh:
    """A solid of revolution about z from a closed (radius, height) profile that starts and
    ends on the axis, going up the outside and back down the inside."""
    mesh = trimesh.creation.revolve(np.asarray(profile, dtype=np.float64), sections=SECTIONS)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _union(*meshes: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.union(list(meshes), engine="manifold")


def _difference(a: trimesh.Trimesh, *b: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.difference([a, *b], engine="manifold")


def _cyl(radius: float, length: float, axis: str = "z", center=(0, 0, 0)) -> trimesh.Trimesh:
    c = trimesh.creation.cylinder(radius=radius, height=length, sections=32)
    if axis == "x":
        c.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    elif axis == "y":
        c.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    c.apply_translation(center)
    return c


def _box(extents, center=(0, 0, 0), yaw: float = 0.0) -> trimesh.Trimesh:
    b = trimesh.creation.box(extents=extents)
    if yaw:
        b.apply_transform(trimesh.transformations.rotation_matrix(yaw, [0, 0, 1]))
    b.apply_translation(center)
    return b


def _ellipsoid(radii, center) -> trimesh.Trimesh:
    s = trimesh.creation.icosphere(subdivisions=3)
    s.apply_scale(radii)
    s.apply_translation(center)
    return s


# -- glassware: outside up, inside down, walls about 2 mm --------------------------------------

def wineglass() -> trimesh.Trimesh:
    return revolve([(0, 0), (0.035, 0), (0.035, 0.003), (0.012, 0.006), (0.004, 0.012), (0.004, 0.075),
                    (0.010, 0.080), (0.025, 0.090), (0.036, 0.105), (0.040, 0.125), (0.038, 0.150),
                    (0.036, 0.165), (0.034, 0.165), (0.036, 0.150), (0.038, 0.125), (0.034, 0.107),
                    (0.023, 0.093), (0.008, 0.084), (0, 0.083)])


def tumbler() -> trimesh.Trimesh:
    return revolve([(0, 0), (0.023, 0), (0.024, 0.090), (0.022, 0.090), (0.021, 0.006), (0, 0.006)])


def bottle() -> trimesh.Trimesh:
    return revolve([(0, 0), (0.022, 0), (0.023, 0.005), (0.023, 0.130), (0.018, 0.155), (0.011, 0.170),
                    (0.010, 0.205), (0.0115, 0.210), (0.0085, 0.210), (0.008, 0.170), (0.016, 0.154),
                    (0.021, 0.130), (0.021, 0.007), (0, 0.006)])


def flask() -> trimesh.Trimesh:
    """An Erlenmeyer flask: conical body, narrow neck (24 mm)."""
    return revolve([(0, 0), (0.035, 0), (0.036, 0.006), (0.013, 0.090), (0.012, 0.130), (0.0135, 0.135),
                    (0.0105, 0.135), (0.010, 0.090), (0.0335, 0.0075), (0, 0.005)])


def beaker() -> trimesh.Trimesh:
    return revolve([(0, 0), (0.022, 0), (0.022, 0.080), (0.024, 0.082), (0.0205, 0.082), (0.0205, 0.004),
                    (0, 0.004)])


# -- stand-ins for Dex-Net's singulated objects ---------------------------------------------------

def pawn() -> trimesh.Trimesh:
    return revolve([(0, 0), (0.016, 0), (0.016, 0.004), (0.013, 0.007), (0.012, 0.010), (0.008, 0.020),
                    (0.006, 0.030), (0.009, 0.032), (0.009, 0.034), (0.005, 0.036), (0.008, 0.041),
                    (0.008, 0.046), (0.005, 0.051), (0, 0.052)])


def pipe_connector() -> trimesh.Trimesh:
    """A tee: a 22 mm tube with a branch, both hollow."""
    outer = _union(_cyl(0.011, 0.08, "x", (0, 0, 0.011)), _cyl(0.011, 0.045, "z", (0, 0, 0.0335)))
    return _difference(outer, _cyl(0.008, 0.09, "x", (0, 0, 0.011)), _cyl(0.008, 0.05, "z", (0, 0, 0.036)))


def turbine_housing() -> trimesh.Trimesh:
    """A volute: a ring around a hub with a tangential outlet, and a bore through the hub. 40 mm
    across the ring and 48 mm to the outlet's end, so that the YuMi's 50 mm jaws can close on it,
    as Dex-Net's objects were chosen for its gripper (a 70 mm ring admits no top-down grasp, even
    on the true depth)."""
    ring = trimesh.creation.torus(major_radius=0.0135, minor_radius=0.0065, major_sections=48, minor_sections=16)
    ring.apply_translation((0, 0, 0.0085))
    hub = _cyl(0.012, 0.018, "z", (0, 0, 0.009))
    outlet = _cyl(0.0065, 0.028, "x", (0.014, 0.0135, 0.0085))
    return _difference(_union(ring, hub, outlet), _cyl(0.005, 0.04, "z", (0, 0, 0.009)))


def mount() -> trimesh.Trimesh:
    """An L-bracket with two bolt holes."""
    body = _union(_box((0.064, 0.040, 0.006), (0, 0, 0.003)), _box((0.006, 0.040, 0.040), (-0.029, 0, 0.020)))
    return _difference(body, _cyl(0.004, 0.02, "z", (0.012, 0.011, 0.003)), _cyl(0.004, 0.02, "z", (0.012, -0.011, 0.003)))


# -- stand-ins for the paper's physical objects -------------------------------------------------

def tape_dispenser() -> trimesh.Trimesh:
    """A handheld tape dispenser: a clear plastic shell 28 mm wide with 2 mm walls, a round
    housing for the roll (60 mm across) and a low nose that carries the cutting edge."""
    def body(inset: float) -> trimesh.Trimesh:
        width = 0.028 - 2 * inset
        housing = _cyl(0.030 - inset, width, "y", (0.010, 0, 0.030))
        nose = _box((0.050 - inset, width, 0.020 - 2 * inset), (-0.030 + inset / 2, 0, 0.010))
        return _union(housing, nose)

    return _difference(body(0.0), body(0.002))


def safety_glasses() -> trimesh.Trimesh:
    """Two lenses, a bridge and two arms, lying open on the table."""
    parts = [_box((0.052, 0.003, 0.040), (-0.030, 0, 0.020), yaw=0.12),
             _box((0.052, 0.003, 0.040), (0.030, 0, 0.020), yaw=-0.12),
             _box((0.016, 0.004, 0.008), (0, 0, 0.034)),
             _box((0.003, 0.12, 0.006), (-0.056, 0.060, 0.033)),
             _box((0.003, 0.12, 0.006), (0.056, 0.060, 0.033))]
    return _union(*parts)


def lion() -> trimesh.Trimesh:
    """A figurine: body, maned head, four legs and a tail."""
    parts = [_ellipsoid((0.034, 0.017, 0.016), (0, 0, 0.034)),
             _ellipsoid((0.018, 0.018, 0.019), (0.030, 0, 0.048)),
             _ellipsoid((0.011, 0.011, 0.011), (0.043, 0, 0.046))]
    for x in (-0.022, 0.022):
        for y in (-0.009, 0.009):
            parts.append(_cyl(0.0055, 0.026, "z", (x, y, 0.013)))
    parts.append(_cyl(0.003, 0.03, "x", (-0.045, 0, 0.04)))
    return _union(*parts)


LIBRARY: dict[str, tuple[Callable[[], trimesh.Trimesh], Material]] = {
    "wineglass": (wineglass, GLASS),
    "tumbler": (tumbler, GLASS),
    "bottle": (bottle, GLASS),
    "flask": (flask, GLASS),
    "beaker": (beaker, GLASS),
    "pawn": (pawn, GLASS),
    "pipe_connector": (pipe_connector, GLASS),
    "turbine_housing": (turbine_housing, GLASS),
    "mount": (mount, GLASS),
    "tape_dispenser": (tape_dispenser, PLASTIC),
    "safety_glasses": (safety_glasses, PLASTIC),
    "lion": (lion, GLASS),
}


def rest_on_origin(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Shift a mesh so that its footprint is centred on the z axis and its lowest point is z = 0."""
    lo, hi = mesh.bounds
    mesh.apply_translation((-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]))
    return mesh


def build(shape: str) -> trimesh.Trimesh:
    builder, _ = LIBRARY[shape]
    mesh = builder()
    if not mesh.is_volume:
        raise RuntimeError(f"library object {shape!r} is not a closed solid")
    return rest_on_origin(mesh)


def load_file(path: Path, scale: float = 1.0) -> trimesh.Trimesh:
    """Any mesh file trimesh reads (.obj, .stl, .ply, ...), scaled to metres."""
    mesh = trimesh.load(path, force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: no triangles found")
    mesh.apply_scale(scale)
    return rest_on_origin(mesh)
