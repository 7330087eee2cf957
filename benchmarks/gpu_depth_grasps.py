"""Grasps planned and tried on the CPU from depth maps a GPU run returned (`gpu.py --depth-at S
--depth-dir DIR` writes DIR/depth_<S>s_<method>.npy for the scene's depth camera): issue 10's
"9/10 lifts after at most 5 s of training", judged by the same grasp and execute stages as the
default pipeline.

    python benchmarks/gpu_depth_grasps.py DIR/depth_5s_threshold.npy [more.npy ...] [--stages FILE]
    python benchmarks/gpu_depth_grasps.py OUT/depths.npz:default/np/0/threshold [...] --stages FILE
    python benchmarks/gpu_depth_grasps.py MAP [...] --stages experiments/own_meshes.toml --scene scene_duck
    python benchmarks/gpu_depth_grasps.py MAP [...] --stages experiments/table1.toml --scene scene@object=wineglass

A map is a .npy of metres (NaN where none) or a key of train_robustness.py's depths.npz (0.1 mm
steps, 0 where none).

Writes a stages file into a scratch folder whose outputs are those of the stages file the scene
comes from (the default `stages.toml`, or `--stages`; its scene stage, `scene` or `--scene NAME`,
run there before, is then cached, not rendered again), with one grasp stage per depth map and
one execute stage over them all; prints each map's lifts.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # the engine's own selector and labels (pipeline.engine.graph), installed or not

COPY_KIND = '''
"""The depth map of a GPU run and the scene's depth camera, as an artifact a grasp stage reads."""
import shutil
from dataclasses import dataclass

from pipeline.engine.errors import UserError
from pipeline.engine.params import InputPath


@dataclass
class Params:
    depth: InputPath | None = None
    """(h, w) float32 z-depth in metres of the scene's depth camera."""
    camera: InputPath | None = None
    """That camera."""


def run(ctx, p):
    if p.depth is None or p.camera is None:
        raise UserError("gpu_depth: give depth and camera")
    shutil.copy(p.depth, ctx.out / "depth.npy")
    shutil.copy(p.camera, ctx.out / "camera.json")
'''


def toml_value(v) -> str:
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return json.dumps(v)


def toml_table(name: str, table: dict) -> str:
    lines = [f"[stages.{name}]"]
    for k, v in table.items():
        lines.append(f"{k} = {toml_value(v)}")
    return "\n".join(lines)


def main() -> None:
    args = sys.argv[1:]
    source = REPO / "stages.toml"
    if "--stages" in args:
        i = args.index("--stages")
        if i + 1 >= len(args):
            raise SystemExit("--stages needs a stages file")
        source = Path(args[i + 1]).resolve()
        del args[i:i + 2]
    scene_name = "scene"
    if "--scene" in args:
        i = args.index("--scene")
        if i + 1 >= len(args):
            raise SystemExit("--scene needs a stage name")
        scene_name = args[i + 1]
        del args[i:i + 2]
    if not args:
        raise SystemExit(__doc__)
    folder = Path(tempfile.gettempdir()) / "gpu_depth_grasps"
    maps = [_depth_map(a, folder / "maps") for a in args]
    doc = tomllib.loads(source.read_text())
    scene = _scene_stage(doc, scene_name, source)
    scene_table = scene_name.partition("@")[0]
    # Mesh files named relative to the source stages file, named absolute here.
    for o in scene.get("objects", []):
        if isinstance(o, dict) and "file" in o:
            o["file"] = str((source.parent / o["file"]).resolve())
    outputs = (source.parent / doc["pipeline"].get("outputs", "outputs")).resolve()
    camera = outputs / doc["pipeline"]["name"] / scene_name / "sensor" / "camera.json"
    if not camera.is_file():
        raise SystemExit(f"{camera} is missing: run `pipeline run {source} --only {scene_name}` first")
    # One scratch folder for every call: the engine keeps an outputs' pipeline name for one
    # stages file, and this one's name is always "gpudepth".
    (folder / "gpu_kinds").mkdir(parents=True, exist_ok=True)
    (folder / "gpu_kinds" / "__init__.py").write_text("")
    (folder / "gpu_kinds" / "gpu_depth.py").write_text(COPY_KIND)
    names = [re.sub(r"[^a-z0-9_]", "_", m.stem.lower()) for m in maps]
    # The source's seed and the scene stage's name: a scene's layout seed comes from both.
    parts = [f'[pipeline]\nname = "gpudepth"\noutputs = "{outputs}"\nseed = {doc["pipeline"].get("seed", 0)}\n',
             _scene_tables(scene_table, scene)]
    for name, m in zip(names, maps):
        parts.append(f'[stages.map_{name}]\nkind = "gpu_kinds.gpu_depth"\ndepth = "{m}"\ncamera = "{camera}"\n')
        parts.append(f'[stages.grasp_{name}]\nkind = "grasp"\ninputs = ["map_{name}"]\ndepth = "depth.npy"\n'
                     f'camera = "camera.json"\n')
    grasps = ", ".join(f'"grasp_{n}"' for n in names)
    parts.append(f'[stages.execute]\nkind = "execute"\ninputs = ["{scene_table}", {grasps}]\n')
    stages = folder / "stages.toml"
    stages.write_text("\n".join(parts))
    env = {**os.environ, "PYTHONPATH": f"{folder}:{REPO}"}
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", str(stages), "--rerun", "off"], cwd=folder, env=env)
    if r.returncode != 0:
        raise SystemExit(f"the grasp run failed (stages file {stages})")
    metrics = json.loads((outputs / "gpudepth" / "execute" / "metrics.json").read_text())
    for name, m in zip(names, maps):
        o = metrics["outcomes"][f"grasp_{name}"]
        tried = sum(o.values())
        others = ", ".join(f"{k} {v}" for k, v in o.items() if v and k != "lifted")
        print(f"{m}: {o['lifted']}/{tried} lifted" + (f" ({others})" if others else ""))


def _depth_map(arg: str, scratch: Path) -> Path:
    """The .npy a map argument names, a depths.npz key written out as one first."""
    path, _, key = arg.partition(".npz:")
    if not key:
        m = Path(arg).resolve()
        if not m.is_file():
            raise SystemExit(f"{m}: no such depth map")
        return m
    import numpy as np

    with np.load(path + ".npz") as z:
        if key not in z:
            raise SystemExit(f"{path}.npz has no map {key!r} (it has {', '.join(sorted(z.files)[:8])}, ...)")
        depth = z[key].astype(np.float32) / 1e4
    depth[depth == 0] = np.nan
    scratch.mkdir(parents=True, exist_ok=True)
    out = scratch / (re.sub(r"[^A-Za-z0-9_]", "_", f"{Path(path).parent.name}_{key}") + ".npy")
    np.save(out, depth)
    return out


def _scene_stage(doc: dict, name: str, source: Path) -> dict:
    """The scene stage's table; for one instance of a matrix (`scene@object=wineglass`, as the
    engine names it) the table with its matrix cut down to that instance's values, so that the
    instance keeps its name (a scene's layout seed comes from it) and its cache entry."""
    from pipeline.engine.graph import _label, _parse_selector

    base, _, selector = name.partition("@")
    if base not in doc["stages"]:
        raise SystemExit(f"{source} has no stage {base!r} (name the scene stage with --scene)")
    scene = dict(doc["stages"][base])
    matrix = scene.get("matrix", {})
    if not selector:
        if matrix:
            first = ",".join(f"{k}={_label(v[0])}" for k, v in matrix.items())
            raise SystemExit(f"{source}: stage {base!r} is a matrix; name one instance, e.g. --scene {base}@{first}")
        return scene
    wanted = _parse_selector(selector)
    if wanted is None:
        raise SystemExit(f"--scene {name}: expected NAME@key=value[,key=value]")
    picked = {}
    for key, label in wanted.items():
        values = [v for v in matrix.get(key, []) if _label(v) == label]
        if not values:
            raise SystemExit(f"{source}: stage {base!r} has no matrix value {key} = {label}")
        picked[key] = values[:1]
    scene["matrix"] = picked
    return scene


def _scene_tables(name: str, scene: dict) -> str:
    """The source stages file's scene stage, nested tables included, so its cache entry is used."""
    flat = {k: v for k, v in scene.items() if not isinstance(v, dict)}
    out = [toml_table(name, flat)]
    for k, v in scene.items():
        if isinstance(v, dict):
            out.append(toml_table(f"{name}.{k}", v))
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    main()
