"""Every stages file the repository ships loads: its stage kinds exist, its parameters are known
and well typed, its inputs resolve (a typo in an experiment would otherwise surface only when its
run reaches that stage, half an hour in)."""

from pathlib import Path

import pytest

from pipeline.engine import graph as G

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted([ROOT / "stages.toml", *(ROOT / "experiments").glob("*.toml"), *(ROOT / "benchmarks").glob("*.toml")])


def test_the_experiments_are_all_here():
    names = {f.stem for f in FILES if f.parent.name == "experiments"}
    assert names == {"table1", "singulated", "threshold", "camera_grid", "lights", "seeds", "own_meshes", "calibrated",
                     "calibrated_default", "declutter", "photo_to_grasp"}


@pytest.mark.parametrize("path", FILES, ids=lambda f: str(f.relative_to(ROOT)))
def test_stages_file_loads(path):
    graph = G.load(path)
    kinds = {s.kind for s in graph.stages.values()}
    assert graph.outputs.is_absolute() and kinds
    if path.parent.name == "experiments" or path.name == "stages.toml":
        assert "report" in kinds or "declutter_report" in kinds


@pytest.mark.parametrize("name", ["table1", "own_meshes", "singulated", "declutter"])
def test_the_singulated_experiments_train_with_the_stage_defaults(name):
    """One set of training defaults serves every object: these experiments set none of their own
    (singulated.toml only its checkpoints, which its protocol asks for)."""
    import tomllib

    doc = tomllib.loads((ROOT / "experiments" / f"{name}.toml").read_text())
    for stage, table in doc["stages"].items():
        if table["kind"] == "train":
            assert set(table) - {"kind", "inputs", "foreach", "checkpoints"} == set(), stage
