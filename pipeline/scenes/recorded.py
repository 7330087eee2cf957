"""A scene stage's ground truth read back as a renderable scene: the objects (meshes, materials,
masses) at poses that may have moved since, the board, the lights, the render settings and the
cameras, so that a stage can render the same world again after a robot has changed it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import trimesh

from pipeline.engine.errors import UserError


@dataclass
class RecordedScene:
    objects: list
    """PlacedObject of every object, at its recorded pose."""
    collision: list[Path]
    """Each object's convex pieces (OBJ, object frame)."""
    frictions: list[float]
    panels: list
    """The lights (pipeline/scenes/lights.Panel)."""
    render: dict
    """The scene's render settings (scene.json's `render`)."""
    table_friction: float
    layout: str = ""
    """How the objects were laid out (the scene stage's `layout`)."""

    @staticmethod
    def load(gt: Path) -> RecordedScene:
        from pipeline.scenes.lights import Panel
        from pipeline.scenes.objects import Material
        from pipeline.scenes.renderer import PlacedObject

        path = Path(gt) / "scene.json"
        try:
            doc = json.loads(path.read_text())
            render = doc["render"]
            records = doc["objects"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise UserError(f"{path}: not a scene record that can be rendered again ({type(e).__name__}: {e}); "
                            "it is written by the scene stage") from None
        objects, collision, frictions = [], [], []
        for k, r in enumerate(records):
            try:
                mesh = trimesh.load(Path(gt) / r["mesh"], force="mesh", process=False)
                m = r["material"]
                material = Material(m["kind"], ior=float(m.get("ior", 1.0)), color=tuple(m.get("color", (0.8,) * 3)),
                                    checker=float(m.get("checker", 0.0)), friction=float(r.get("friction", 0.6)))
                objects.append(PlacedObject(r["name"], mesh, np.asarray(r["pose"], np.float64).reshape(4, 4),
                                            material, float(r["mass"])))
                collision.append(Path(gt) / r["collision"])
                frictions.append(material.friction)
            except (KeyError, ValueError, TypeError, OSError) as e:
                raise UserError(f"{path}: objects[{k}] is incomplete ({type(e).__name__}: {e})") from None
        panels = [Panel(np.asarray(l["center"], np.float64), np.asarray(l["u"], np.float64),
                        np.asarray(l["v"], np.float64), np.asarray(l["radiance"], np.float64))
                  for l in doc.get("lights", [])]
        return RecordedScene(objects, collision, frictions, panels, render,
                             float(doc.get("table", {}).get("friction", 0.6)), str(doc.get("layout", "")))

    def moved(self, poses: dict[str, np.ndarray]) -> list:
        """The objects named in `poses` (object-to-world, (4, 4)) at those poses, in record order;
        the others (taken away) left out."""
        return [replace(o, pose=np.asarray(poses[o.name], np.float64)) for o in self.objects if o.name in poses]

    def renderer(self, objects: list, device: str = "cpu"):
        """A SceneRenderer of these objects on the scene's board and table under its lights."""
        from pipeline.scenes import board as B
        from pipeline.scenes.renderer import SceneRenderer

        r = self.render
        board = B.make_board(half=r["board"]["half"], marker=r["board"]["marker"])
        return SceneRenderer(objects, board, self.panels, table_half=r["table_half"], env_scale=r["environment"],
                             device=device)

    def sensor_model(self):
        from pipeline.scenes.renderer import SensorModel

        s = self.render["sensor"]
        return SensorModel(projector_baseline=s["projector_baseline"], grazing_deg=s["grazing_deg"],
                           highlight_radiance=s["highlight_radiance"], noise_sigma=s["noise_sigma"])
