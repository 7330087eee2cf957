"""Shared fixtures: a throwaway project folder with its own test-only stage kinds."""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import sys
import textwrap
from pathlib import Path

import pytest

sys.dont_write_bytecode = True  # tests edit kind sources within the same second

REPO = Path(__file__).resolve().parent.parent

PLAIN_TRAINING = dict(occupancy_warmup=256, occupancy_rewarm=0.0, distortion=0.0, distortion_cap=0.0,
                      distortion_ramp=0.0, near_plane=0.0)
"""TrainConfig without the train stage's tuned extras (its defaults): no distortion loss, no
near plane, no occupancy rewarm, a long warm-up; what the trainer's own tests are written for."""


@pytest.fixture(scope="session", autouse=True)
def shared_hull_cache(tmp_path_factory):
    """One cache of convex decompositions for the whole run (pipeline/sim/hulls.py), not the
    user's: the scene tests decompose the same few meshes many times over."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("DEXNERF_CACHE_DIR", str(tmp_path_factory.mktemp("dexnerf_cache")))
        yield

COUNTER = '''
"""Test kind: adds its value to its inputs' values; counts its invocations."""
import os
from dataclasses import dataclass

from kinds.helper import scale


@dataclass
class Params:
    value: int = 1
    """A number."""
    salt: int = 0
    """Changes the key but not the output (for early-cutoff tests)."""


def run(ctx, p):
    with open(os.environ["COUNT_LOG"], "a") as f:
        f.write(ctx.name + "\\n")
    total = scale(p.value)
    for ref in ctx._inputs:
        for a in ctx.inputs(ref):
            total += int((a.path / "value.txt").read_text())
    (ctx.out / "value.txt").write_text(str(total))
    ctx.write_metrics({"total": total})
'''

HELPER = '''
def scale(x):
    return x * 2
'''


def run_cli(root: Path, *args: str) -> tuple[int, str, str]:
    """`pipeline ARGS` in-process from folder `root`; (exit code, stdout, stderr)."""
    from pipeline.engine import cli

    out, err = io.StringIO(), io.StringIO()
    cwd = os.getcwd()
    os.chdir(root)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = cli.main(list(args))
    finally:
        os.chdir(cwd)
    return code, out.getvalue(), err.getvalue()


class Project:
    """A folder with kinds/ (importable as `kinds`) and a stages.toml, run in-process."""

    def __init__(self, root: Path):
        self.root = root
        self.log = root / "count.log"
        (root / "kinds").mkdir(exist_ok=True)
        (root / "kinds" / "__init__.py").write_text("")
        self.write("kinds/counter.py", COUNTER)
        self.write("kinds/helper.py", HELPER)

    def write(self, rel: str, text: str) -> Path:
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text).lstrip())
        return path

    def stages(self, text: str) -> Path:
        return self.write("stages.toml", text)

    def edit(self, rel: str, old: str, new: str) -> None:
        path = self.root / rel
        text = path.read_text()
        assert old in text, f"{old!r} not in {rel}"
        path.write_text(text.replace(old, new, 1))

    def cli(self, *args: str) -> tuple[int, str, str]:
        """Run `pipeline ARGS` in-process from the project folder; (exit code, stdout, stderr)."""
        from pipeline.engine import codehash

        for name in [m for m in sys.modules if m == "kinds" or m.startswith("kinds.")]:
            del sys.modules[name]
        importlib.invalidate_caches()
        codehash._top_root.cache_clear()
        return run_cli(self.root, *args)

    def run(self, *args: str) -> list[str]:
        """`pipeline run --rerun off ARGS`; the stage instances that ran, in order."""
        self.log.write_text("")
        code, out, err = self.cli("run", "--rerun", "off", *args)
        assert code == 0, err
        return self.log.read_text().split()

    def value(self, stage: str, pipeline: str = "t") -> int:
        return int((self.root / "outputs" / pipeline / stage / "value.txt").read_text())


@pytest.fixture
def project(tmp_path, monkeypatch) -> Project:
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("COUNT_LOG", str(tmp_path / "count.log"))
    return Project(tmp_path)
