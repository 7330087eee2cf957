"""The pile's NeRF from one grasp to the next (Evo-NeRF's re-use of weights).

The first field is a train stage's model of the untouched pile. After each grasp the rig captures
the pile again and the field trains on the new views: warm-started, it starts from the previous
field and environment map and trains `update_steps` steps with a fresh Adam and a fresh
occupancy grid (the objects taken away and moved must be marched through again); from scratch,
a new field trains as many steps as the first one did. Either way the learning-rate schedule,
the distortion ramp and the occupancy warm-up are those of the train stage, over the steps run.
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace

import numpy as np


class PileNerf:
    def __init__(self, state: dict[str, np.ndarray]):
        """`state`: a model.npz's arrays (the first field)."""
        from pipeline.nerf.field import FieldConfig
        from pipeline.nerf.trainer import TrainConfig

        config = json.loads(str(state["config"]))
        self.field_cfg = FieldConfig(**config["field"])
        self.train_cfg = replace(TrainConfig(**config["train"]), refine_poses=False, refine_focal=False)
        """The first field's training settings, without pose refinement: the rig's cameras are
        the ones it was calibrated with, every step."""
        self.metres_per_unit = float(config.get("metres_per_unit", 1.0))
        self.box = np.asarray(state["box"], np.float64)
        self.state = {k: np.asarray(v) for k, v in state.items()}
        self.updates = 0

    def update(self, views, steps: int | None, seed: int, progress=None) -> int:
        """Train on new views: from the current field for `steps` steps, or (`steps` None) a new
        field for as many steps as the first one. Returns the steps run."""
        from pipeline.nerf.trainer import Trainer

        cfg = replace(self.train_cfg, iterations=steps or self.train_cfg.iterations, seed=seed)
        trainer = Trainer(self.field_cfg, cfg, views, self.box)
        if steps is not None:
            trainer.warm_start(self.state)
        for _ in range(cfg.iterations):
            trainer.step(want_loss=False)
            if progress is not None:
                progress()
        self.state = trainer.state()
        self.state["config"] = np.array(json.dumps({"field": asdict(self.field_cfg), "train": asdict(cfg),
                                                    "metres_per_unit": self.metres_per_unit}))
        self.updates += 1
        return cfg.iterations

    def depth(self, camera, method: str, threshold: float) -> np.ndarray:
        """(h, w) float32 z-depth in metres of the current field for a camera placed in metres:
        `threshold` (the first sample above m = `threshold` per metre) or `vanilla` (expected)."""
        from pipeline.nerf.depth_renderer import DensityModel, DepthConfig, DepthRenderer

        renderer = DepthRenderer(DensityModel.from_state(self.state), DepthConfig(threshold=threshold))
        pose = camera.c2w.copy()
        pose[:3, 3] /= self.metres_per_unit
        rendered = renderer.render(camera.with_pose(pose), threshold_only=method == "threshold")
        return rendered[method].astype(np.float32)
