"""The one place that knows Rerun: the run's recording, entity paths and archetypes.

Each run opens one recording (lazily, when the first stage starts). Every stage logs under
its own entity root, `/<stage name>/...`, through a `StageLog` it receives as `ctx.log`, and
keeps its own timelines (a stage's `iteration` or `trial` starts fresh when the stage starts).
rerun-sdk is imported only here and only when a recording is opened, so a machine without it
runs stages with `--rerun off` (or with a warning under the default mode).
"""

from __future__ import annotations

import os
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.engine.errors import UserError

MODES = ("save", "spawn", "connect", "off")


@dataclass(frozen=True)
class RerunMode:
    kind: str
    """save | spawn | connect | off"""
    arg: str | None = None
    """The file for save, the URL for connect."""
    explicit: bool = True

    @staticmethod
    def parse(text: str | None) -> "RerunMode":
        if text is None:
            return RerunMode("save", explicit=False)
        kind, eq, arg = text.partition("=")
        if kind not in MODES or (eq and kind not in ("save", "connect")) or (eq and not arg):
            raise UserError(f"--rerun {text!r}: expected save, save=FILE.rrd, spawn, connect, connect=URL or off")
        return RerunMode(kind, arg or None)


class Recording:
    """One Rerun recording for a whole `pipeline run`, opened on first use."""

    def __init__(self, mode: RerunMode, application_id: str, default_file: Path,
                 recording_id: str | None = None):
        self.mode = mode
        self.application_id = application_id
        self.default_file = default_file
        self.recording_id = recording_id or os.environ.get("PIPELINE_RERUN_RECORDING_ID") or uuid.uuid4().hex
        self._stream: Any = None
        self._opened = False
        self.file: Path | None = None
        if mode.kind != "off" and mode.explicit:
            import importlib.util

            if importlib.util.find_spec("rerun") is None:
                raise UserError(f"--rerun {mode.kind}: rerun-sdk is not installed; install it or pass --rerun off")

    @property
    def save_file(self) -> Path:
        """Where `save` mode writes: save=FILE's file, else the run's default."""
        return Path(self.mode.arg) if self.mode.arg else self.default_file

    def _open(self) -> Any:
        if self._opened:
            return self._stream
        self._opened = True
        if self.mode.kind == "off":
            return None
        try:
            import rerun as rr
        except ImportError:
            print("warning: rerun-sdk is not installed; running without a recording (--rerun off)",
                  file=sys.stderr)
            return None
        stream = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
        if self.mode.kind == "save":
            self.file = self.save_file
            self.file.parent.mkdir(parents=True, exist_ok=True)
            stream.save(str(self.file))
        elif self.mode.kind == "spawn":
            stream.spawn()
        else:
            stream.connect_grpc(self.mode.arg) if self.mode.arg else stream.connect_grpc()
        stream.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._stream = stream
        return stream

    def stage(self, name: str) -> "StageLog":
        stream = self._open()
        if stream is None:
            return StageLog(None, name)
        stream.reset_time()
        return StageLog(stream, name)

    def close(self) -> None:
        if self._stream is not None:
            try:
                self._stream.flush(timeout_sec=30)
            finally:
                self._stream.disconnect()
                self._stream = None


class StageLog:
    """What a stage logs to Rerun, under `/<stage>/`. Every method is a no-op when disabled."""

    def __init__(self, stream: Any, stage: str):
        self._stream = stream
        self.stage = stage
        if stream is not None:
            import rerun as rr

            self._rr = rr
            self.root = "/" + rr.escape_entity_path_part(stage)

    @property
    def enabled(self) -> bool:
        return self._stream is not None

    def path(self, name: str) -> str:
        return f"{self.root}/{name.strip('/')}" if name else self.root

    def set_time(self, timeline: str, value: int | float) -> None:
        """Set this stage's timeline: an int is a sequence (iteration, trial), a float is seconds."""
        if self._stream is None:
            return
        if isinstance(value, (int, np.integer)):
            self._stream.set_time(timeline, sequence=int(value))
        else:
            self._stream.set_time(timeline, duration=float(value))

    def log(self, name: str, archetype: Any, static: bool = False) -> None:
        """Log any Rerun archetype under this stage's root (the escape hatch)."""
        if self._stream is not None:
            self._stream.log(self.path(name), archetype, static=static)

    def clear(self, name: str) -> None:
        """Take an entity and everything under it out of the view from the current time on."""
        if self._stream is not None:
            self.log(name, self._rr.Clear(recursive=True))

    def scalar(self, name: str, value: float) -> None:
        if self._stream is not None:
            self.log(name, self._rr.Scalars(float(value)))

    def text(self, name: str, message: str, level: str = "INFO") -> None:
        if self._stream is not None:
            self.log(name, self._rr.TextLog(message, level=level))

    def document(self, name: str, markdown: str) -> None:
        """A Markdown document (shown in a text-document view)."""
        if self._stream is not None:
            self.log(name, self._rr.TextDocument(markdown, media_type=self._rr.MediaType.MARKDOWN), static=True)

    def image(self, name: str, rgb: np.ndarray) -> None:
        """(H, W, 3|4) uint8 or float image."""
        if self._stream is not None:
            self.log(name, self._rr.Image(rgb))

    def depth(self, name: str, depth_m: np.ndarray, K: np.ndarray | None = None) -> None:
        """(H, W) float depth in metres (NaN for holes, shown as empty); with intrinsics K, also
        a pinhole so the viewer can back-project it."""
        if self._stream is None:
            return
        if K is not None:
            h, w = depth_m.shape
            self.log(name, self._rr.Pinhole(image_from_camera=np.asarray(K, dtype=np.float32),
                                            resolution=[w, h]))
            name = f"{name}/depth"
        self.log(name, self._rr.DepthImage(np.nan_to_num(depth_m.astype(np.float32), nan=0.0), meter=1.0))

    def camera(self, name: str, camera: Any, image: np.ndarray | None = None, depth: np.ndarray | None = None,
               static: bool = False) -> None:
        """A posed pinhole camera (a pipeline.cameras.Camera, OpenGL axes) drawn as a frustum,
        with its image and depth under it."""
        if self._stream is None:
            return
        rr = self._rr
        c2w = np.asarray(camera.c2w, dtype=np.float32)
        self.log(name, rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]), static=static)
        self.log(name, rr.Pinhole(image_from_camera=np.asarray(camera.K, dtype=np.float32),
                                  resolution=[camera.width, camera.height], camera_xyz=rr.ViewCoordinates.RUB,
                                  image_plane_distance=0.05), static=static)
        if image is not None:
            self.log(f"{name}/image", rr.Image(image), static=static)
        if depth is not None:
            self.log(f"{name}/depth", rr.DepthImage(np.nan_to_num(depth.astype(np.float32), nan=0.0), meter=1.0),
                     static=static)

    def mesh(self, name: str, vertices: np.ndarray, faces: np.ndarray, color=(200, 200, 200, 255),
             static: bool = True) -> None:
        """A triangle mesh in world coordinates; `color` is RGBA 0-255 (alpha < 255 for glass)."""
        if self._stream is not None:
            self.log(name, self._rr.Mesh3D(vertex_positions=np.asarray(vertices, np.float32),
                                           triangle_indices=np.asarray(faces, np.uint32),
                                           albedo_factor=list(color)), static=static)

    def points2d(self, name: str, positions: np.ndarray, colors=None, radii: float | None = None) -> None:
        """(n, 2) pixel positions over the image logged at `name`'s parent (our pixel convention)."""
        if self._stream is not None:
            self.log(name, self._rr.Points2D(np.asarray(positions, np.float32), colors=colors, radii=radii))

    def points(self, name: str, positions: np.ndarray, colors: np.ndarray | None = None,
               radii: float | np.ndarray | None = None) -> None:
        if self._stream is not None:
            self.log(name, self._rr.Points3D(positions, colors=colors, radii=radii))

    def boxes(self, name: str, centers: np.ndarray, half_sizes: np.ndarray, quaternions: np.ndarray,
              colors: np.ndarray | None = None, static: bool = False) -> None:
        """Oriented boxes: centres and half sizes (n, 3) in world units, rotations as (n, 4)
        quaternions (x, y, z, w), colours (n, 4) RGBA 0-255."""
        if self._stream is not None:
            self.log(name, self._rr.Boxes3D(centers=np.asarray(centers, np.float32),
                                            half_sizes=np.asarray(half_sizes, np.float32),
                                            quaternions=np.asarray(quaternions, np.float32),
                                            colors=None if colors is None else np.asarray(colors, np.uint8)),
                     static=static)

    def cylinders(self, name: str, centers: np.ndarray, lengths: np.ndarray, radii: np.ndarray,
                  quaternions: np.ndarray, colors: np.ndarray | None = None, static: bool = False) -> None:
        """Cylinders along their local z: centres (n, 3), lengths and radii (n,), rotations (n, 4)
        quaternions (x, y, z, w), colours (n, 4) RGBA 0-255."""
        if self._stream is not None:
            self.log(name, self._rr.Cylinders3D(centers=np.asarray(centers, np.float32), lengths=np.asarray(lengths, np.float32),
                                                radii=np.asarray(radii, np.float32),
                                                quaternions=np.asarray(quaternions, np.float32),
                                                colors=None if colors is None else np.asarray(colors, np.uint8)),
                     static=static)

    def pose(self, name: str, translation: np.ndarray, quaternion: np.ndarray, static: bool = False) -> None:
        """Place the entity `name` (and what is logged under it, in its own frame) at a pose:
        translation (3,), rotation as a quaternion (x, y, z, w)."""
        if self._stream is not None:
            self.log(name, self._rr.Transform3D(translation=np.asarray(translation, np.float32),
                                                quaternion=np.asarray(quaternion, np.float32)), static=static)

    def poses_over_time(self, name: str, timeline: str, seconds: np.ndarray, translations: np.ndarray,
                        quaternions: np.ndarray, sequences: dict[str, np.ndarray] | None = None) -> None:
        """A whole trajectory of the entity's pose in one batch: seconds (k,) on `timeline`,
        translations (k, 3), quaternions (k, 4) (x, y, z, w); `sequences` adds sequence
        timelines ({'trial': (k,) ints})."""
        if self._stream is None:
            return
        rr = self._rr
        indexes = [rr.TimeColumn(timeline, duration=np.asarray(seconds, np.float64))]
        indexes += [rr.TimeColumn(t, sequence=np.asarray(v, np.int64)) for t, v in (sequences or {}).items()]
        self._stream.send_columns(self.path(name), indexes=indexes, columns=rr.Transform3D.columns(
            translation=np.asarray(translations, np.float32), quaternion=np.asarray(quaternions, np.float32)))
