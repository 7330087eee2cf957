"""Light rigs: emissive rectangular panels above the table, facing down.

Both rigs emit the same total power (radiance x area), as in the paper's one-light vs 5 x 5
comparison: the array spreads it over N x N smaller panels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Panel:
    center: np.ndarray
    u: np.ndarray
    """Half-edge vectors; cross(u, v) points down, the side the panel emits to."""
    v: np.ndarray
    radiance: np.ndarray

    @property
    def area(self) -> float:
        return float(4 * np.linalg.norm(np.cross(self.u, self.v)))


def _panel(x: float, y: float, z: float, half: float, radiance: float) -> Panel:
    # cross((0, h, 0), (h, 0, 0)) = (0, 0, -h^2): emits downwards.
    return Panel(np.array([x, y, z]), np.array([0.0, half, 0.0]), np.array([half, 0.0, 0.0]),
                 np.full(3, radiance, dtype=np.float64))


def single(height: float = 1.2, size: float = 0.4, radiance: float = 30.0) -> list[Panel]:
    """One square panel of side `size` straight above the table centre."""
    return [_panel(0.0, 0.0, height, size / 2, radiance)]


def array(n: int = 5, height: float = 1.2, spacing: float = 0.4, size: float = 0.4,
          radiance: float = 30.0) -> list[Panel]:
    """n x n panels `spacing` apart, each of side size / n, with the single panel's total power."""
    if n < 1:
        raise ValueError("a light array needs n >= 1")
    each = size / n
    per_panel = radiance * size**2 / (n * n * each**2)
    offsets = (np.arange(n) - (n - 1) / 2) * spacing
    return [_panel(float(x), float(y), height, each / 2, per_panel) for x in offsets for y in offsets]


def total_power(panels: list[Panel]) -> float:
    """Radiance x area summed (proportional to emitted power for Lambertian panels)."""
    return float(sum(p.radiance.mean() * p.area for p in panels))
