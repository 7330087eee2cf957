"""The views a calibration starts from: image files, their split, and nominal cameras.

Sources: an upstream stage's dataset (transforms_train.json and transforms_test.json, as the
scene stage writes), a NeRF-format dataset (a transforms.json file, or a folder with
transforms_{train,test,val}.json as in the Blender and Dex-NeRF datasets; `file_path` with or
without an extension), or a plain folder of photos.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from pipeline.cameras import Camera
from pipeline.engine.errors import UserError
from pipeline.formats.transforms import camera_problem, frame_label, read_transforms

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


@dataclass
class View:
    path: Path
    split: str
    """'train' or 'test'."""
    camera: Camera | None = None
    """The pose and intrinsics the source gives (None for bare photos)."""


def resolve_image(path: Path) -> Path:
    """`path`, or `path` with an image extension added (Blender datasets omit it)."""
    if path.is_file():
        return path
    for suffix in IMAGE_SUFFIXES:
        candidate = path.with_name(path.name + suffix)
        if candidate.is_file():
            return candidate
    return path


def from_transforms(source: Path, stage: str | None = None) -> list[View]:
    """Views of a NeRF-format dataset: a transforms file, or a folder holding split files.
    `stage`: the input stage whose artifact folder `source` is, so that messages name its files
    (`transforms_train.json (from stage scene)`) rather than their place in the cache."""
    source = Path(source)
    shown = (lambda f: f"{f.name} (from stage {stage})") if stage else str
    if source.is_dir():
        files = [(source / f"transforms_{s}.json", s) for s in ("train", "test")]
        files = [(f, s) for f, s in files if f.is_file()]
        if not files and (source / "transforms.json").is_file():
            files = [(source / "transforms.json", "train")]
        if not files:
            where = f"stage {stage}" if stage else str(source)
            raise UserError(f"calibrate: {where}: no transforms.json or transforms_train.json in this folder")
    else:
        files = [(source, "train")]
    views = []
    for file, split in files:
        try:
            cams, paths, doc = read_transforms(file)
        except OSError as e:
            raise UserError(f"calibrate: {shown(file)}: cannot read it ({e.strerror or e})") from None
        except ValueError as e:  # JSONDecodeError included; read_transforms names the file and frame
            raise UserError(f"calibrate: {shown(file)}: not a readable transforms file "
                            f"({str(e).replace(str(file) + ': ', '')})") from None
        # Checked at import, before anything is copied, and named as the user's file writes them.
        for i, (p, c) in enumerate(zip(paths, cams)):
            label = frame_label(i, doc["frames"][i]["file_path"])
            problem = camera_problem(c)
            if problem:
                raise UserError(f"calibrate: {shown(file)}: {label}: {problem}")
            image = resolve_image(p)
            if not image.is_file():
                raise UserError(f"calibrate: {shown(file)}: {label}: image not found"
                                + ("" if stage else f" (no file {image})"))
            views.append(View(image, split, c))
    return views


def from_folder(folder: Path, test_every: int = 0) -> list[View]:
    files = sorted(p for p in Path(folder).iterdir() if p.suffix in IMAGE_SUFFIXES)
    if not files:
        raise UserError(f"{folder}: no .png or .jpg images")
    return [View(p, "test" if test_every and i % test_every == 0 else "train") for i, p in enumerate(files)]


def link_or_copy(src: Path, dst: Path) -> None:
    """Hard-link an image into the artifact (no copy on one filesystem), else copy it."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)
