"""A run's recording holds what its stages logged, on each stage's own timeline."""

from rerun.chunk import RrdReader

LOGGER = '''
from dataclasses import dataclass

import numpy as np


@dataclass
class Params:
    steps: int = 3
    """How many values to log."""
    timeline: str = "iteration"
    """The stage's timeline."""


def run(ctx, p):
    for i in ctx.track(range(p.steps), "logging"):
        ctx.log.set_time(p.timeline, i)
        ctx.log.scalar("loss", 1.0 / (i + 1))
    ctx.log.depth("camera", np.ones((4, 6), np.float32), K=np.eye(3))
    (ctx.out / "done.txt").write_text("ok")
'''

STAGES = """
[pipeline]
name = "viz"

[stages.train]
kind = "kinds.logger"

[stages.execute]
kind = "kinds.logger"
inputs = ["train"]
steps = 2
timeline = "trial"

[stages.sweep]
kind = "kinds.logger"
matrix = { steps = [1] }
"""


def _chunks(path):
    out = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        cols = {name: batch.column(name).to_pylist() for name in batch.schema.names
                if name not in ("log_time", "rerun.controls.RowId")}
        out.setdefault(chunk.entity_path, []).append(cols)
    return out


def test_recording_holds_entities_and_timelines(project):
    project.write("kinds/logger.py", LOGGER)
    project.stages(STAGES)
    code, out, err = project.cli("run")
    assert code == 0, err
    rrd = project.root / "outputs" / "viz.rrd"
    assert "rerun recording: outputs/viz.rrd" in err
    entries = RrdReader(rrd).recordings()
    assert len(entries) == 1 and entries[0].application_id == "viz"

    chunks = _chunks(rrd)
    (train,) = chunks["/train/loss"]
    assert train["iteration"] == [0, 1, 2]
    assert [v[0] for v in train["Scalars:scalars"]] == [1.0, 0.5, 1.0 / 3]
    (execute,) = chunks["/execute/loss"]
    assert execute["trial"] == [0, 1] and "iteration" not in execute  # its own timeline
    assert r"/sweep\@steps\=1/loss" in chunks
    assert "/train/camera" in chunks and "/train/camera/depth" in chunks

    # A run with nothing to do does not overwrite the last recording.
    size = rrd.stat().st_size
    code, out, err = project.cli("run")
    assert code == 0 and "nothing to do" in err and rrd.stat().st_size == size


def test_rerun_off_and_save_to_a_chosen_file(project):
    project.write("kinds/logger.py", LOGGER)
    project.stages(STAGES)
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0 and not (project.root / "outputs" / "viz.rrd").exists()
    code, _, err = project.cli("run", "--force", "train", "--rerun", "save=mine.rrd")
    assert code == 0
    chunks = _chunks(project.root / "mine.rrd")
    assert "/train/loss" in chunks and "/execute/loss" in chunks and r"/sweep\@steps\=1/loss" not in chunks


def test_runs_without_rerun_sdk(project, monkeypatch):
    import sys

    project.write("kinds/logger.py", LOGGER)
    project.stages(STAGES)
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    code, _, err = project.cli("run", "--rerun", "off")
    assert code == 0, err
    code, _, err = project.cli("run", "--force", "train")
    assert code == 0 and "rerun-sdk is not installed; running without a recording" in err
    monkeypatch.setattr("importlib.util.find_spec", lambda name, *a: None)
    code, _, err = project.cli("run", "--force", "train", "--rerun", "spawn")
    assert code == 2 and "rerun-sdk is not installed" in err
    assert not any((project.root / "outputs" / "tmp").iterdir())
