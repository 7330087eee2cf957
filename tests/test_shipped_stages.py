"""Every stages file the repository ships loads: its stage kinds exist, its parameters are known
and well typed, its inputs resolve (a typo in an experiment would otherwise surface only when its
run reaches that stage, half an hour in)."""

from pathlib import Path

import pytest

from pipeline import graph as G

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted([ROOT / "stages.toml", *(ROOT / "experiments").glob("*.toml"), *(ROOT / "benchmarks").glob("*.toml")])


def test_the_experiments_are_all_here():
    names = {f.stem for f in FILES if f.parent.name == "experiments"}
    assert names == {"table1", "singulated", "threshold", "camera_grid", "lights", "seeds"}


@pytest.mark.parametrize("path", FILES, ids=lambda f: str(f.relative_to(ROOT)))
def test_stages_file_loads(path):
    graph = G.load(path)
    kinds = {s.kind for s in graph.stages.values()}
    assert graph.outputs.is_absolute() and kinds
    if path.parent.name == "experiments" or path.name == "stages.toml":
        assert "report" in kinds
