"""`pipeline run --executor ray` on a local Ray instance of 2 CPUs: the same cache keys and
artifacts as the local executor, a killed worker retried once in a fresh folder, a worker
that dies twice reported as failed with nothing of it cached."""

import json
import os
import shutil

import pytest

ray = pytest.importorskip("ray")

from pipeline.engine.cache import MANIFEST  # noqa: E402
from test_engine import MATRIX  # noqa: E402

pytestmark = pytest.mark.slow  # each test starts a Ray instance

DIES = '''
"""Test kind: writes a partial file, then its worker is killed unless DIED_ONCE exists (always,
with always = true)."""
import os
import signal
from dataclasses import dataclass


@dataclass
class Params:
    always: bool = False
    """Die on every attempt."""


def run(ctx, p):
    (ctx.out / "partial.txt").write_text("half-written")
    marker = os.environ["DIED_ONCE"]
    if p.always or not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    os.remove(ctx.out / "partial.txt")
    (ctx.out / "value.txt").write_text("7")
'''

RAISES = '''
"""Test kind: fails with a UserError."""
from dataclasses import dataclass

from pipeline.engine.errors import UserError


@dataclass
class Params:
    pass


def run(ctx, p):
    raise UserError("this stage refuses its input")
'''


@pytest.fixture
def local_ray(project):
    """A local Ray instance of 2 CPUs whose workers see this test's environment."""
    env = {k: os.environ[k] for k in ("COUNT_LOG", "DIED_ONCE") if k in os.environ}
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env})
    yield
    ray.shutdown()


def pointers(project) -> dict:
    """stage instance -> (its cache key, its artifact's content digest, its value)."""
    pipeline = project.root / "outputs" / "t"
    return {name: (os.path.basename(os.readlink(pipeline / name)),
                   json.loads((pipeline / name / MANIFEST).read_text())["output"], project.value(name))
            for name in sorted(os.listdir(pipeline)) if not name.startswith(".")}


@pytest.fixture
def died_once(tmp_path, monkeypatch):
    monkeypatch.setenv("DIED_ONCE", str(tmp_path / "died_once"))
    return tmp_path / "died_once"


def test_matrix_sweep_on_ray_gives_the_local_keys_and_artifacts(project):
    project.stages(MATRIX)
    local = project.run()
    expected = pointers(project)
    assert len(expected) == 12
    shutil.rmtree(project.root / "outputs")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"COUNT_LOG": os.environ["COUNT_LOG"]}})
    try:
        ran = project.run("--executor", "ray")
        assert sorted(ran) == sorted(local)
        assert pointers(project) == expected  # the same cache keys and the same values
        assert project.run("--executor", "ray") == []  # and then fresh
    finally:
        ray.shutdown()


def test_killed_worker_is_retried_once_and_no_partial_entry_is_cached(project, died_once, local_ray):
    project.write("kinds/dies.py", DIES)
    project.stages("""
[pipeline]
name = "t"

[stages.dies]
kind = "kinds.dies"

[stages.after]
kind = "kinds.counter"
inputs = ["dies"]
""")
    project.log.write_text("")
    code, out, err = project.cli("run", "--rerun", "off", "--executor", "ray")
    assert code == 0, err
    assert died_once.exists()  # the first attempt was killed
    assert "its first Ray worker died; attempt 2 ran it" in err
    entry = project.root / "outputs" / "t" / "dies"
    assert sorted(os.listdir(entry)) == sorted([MANIFEST, "value.txt"])  # nothing of the killed attempt
    assert project.value("after") == 7 + 2
    assert not any((project.root / "outputs" / "tmp").iterdir())  # the attempts' scratch is gone


def test_worker_dying_twice_fails_the_stage_and_caches_nothing(project, died_once, local_ray):
    project.write("kinds/dies.py", DIES)
    project.write("kinds/raises.py", RAISES)
    project.stages("""
[pipeline]
name = "t"

[stages.dies]
kind = "kinds.dies"
always = true

[stages.after]
kind = "kinds.counter"
inputs = ["dies"]

[stages.refuses]
kind = "kinds.raises"

[stages.side]
kind = "kinds.counter"
""")
    project.log.write_text("")
    code, out, err = project.cli("run", "--rerun", "off", "--executor", "ray")
    assert code == 1
    assert "stage dies failed: its Ray worker died on both tries" in err
    assert "stage refuses failed: this stage refuses its input" in err  # a stage's error is not retried
    assert "skip after" in err
    assert project.value("side") == 2  # the independent branch ran
    assert not (project.root / "outputs" / "t" / "dies").exists()
    assert len(list((project.root / "outputs" / "objects").iterdir())) == 1  # side's entry only
    assert not any((project.root / "outputs" / "tmp").iterdir())


def test_tasks_log_into_the_runs_one_recording(project, local_ray):
    """Each Ray task logs with the run's recording id into a file of its own; the run merges
    them into outputs/<name>.rrd: one recording, every stage's entities and timelines."""
    from rerun.chunk import RrdReader
    from test_rerun import LOGGER, STAGES, _chunks

    project.write("kinds/logger.py", LOGGER)
    project.stages(STAGES)
    code, out, err = project.cli("run", "--executor", "ray")
    assert code == 0, err
    rrd = project.root / "outputs" / "viz.rrd"
    assert "rerun recording: outputs/viz.rrd" in err
    entries = RrdReader(rrd).recordings()
    assert len(entries) == 1 and entries[0].application_id == "viz"
    chunks = _chunks(rrd)
    assert [row for c in chunks["/train/loss"] for row in c["iteration"]] == [0, 1, 2]
    assert [row for c in chunks["/execute/loss"] for row in c["trial"]] == [0, 1]
    assert r"/sweep\@steps\=1/loss" in chunks
    assert not any((project.root / "outputs" / "tmp").iterdir())  # the tasks' files merged away
    # A second run's recording is its own, not merged into the first's.
    project.edit("stages.toml", "steps = 2", "steps = 3")
    code, out, err = project.cli("run", "--executor", "ray")
    assert code == 0, err
    again = RrdReader(rrd).recordings()
    assert len(again) == 1 and again[0].recording_id != entries[0].recording_id
    chunks = _chunks(rrd)
    assert "/train/loss" not in chunks and [row for c in chunks["/execute/loss"] for row in c["trial"]] == [0, 1, 2]
    # save=FILE: the tasks' recordings merge into that file.
    project.edit("stages.toml", "steps = 3", "steps = 4")
    code, out, err = project.cli("run", "--executor", "ray", "--rerun", "save=elsewhere.rrd")
    assert code == 0, err
    chunks = _chunks(project.root / "elsewhere.rrd")
    assert [row for c in chunks["/execute/loss"] for row in c["trial"]] == [0, 1, 2, 3]


def test_train_and_depth_ask_for_a_gpu_only_on_cuda():
    from pipeline.engine.graph import load_kind
    from pipeline.engine.runner import stage_resources

    class Stage:  # what stage_resources reads of a graph's stage
        def __init__(self, kind):
            self.module = load_kind(kind)
            self.params = self.module.Params()

    for kind in ("train", "depth"):
        assert stage_resources(Stage(kind), "cuda") == {"num_cpus": 1, "num_gpus": 1}
        assert stage_resources(Stage(kind), "cpu") == {"num_cpus": 1}
        assert stage_resources(Stage(kind), "auto") == {"num_cpus": 1}
    assert stage_resources(Stage("grasp"), "cuda") == {"num_cpus": 1}


def test_executor_options_are_checked(project, monkeypatch):
    project.stages(MATRIX)
    code, out, err = project.cli("run", "--rerun", "off", "--address", "auto")
    assert code == 2 and "--address is for --executor ray" in err
    monkeypatch.setitem(__import__("sys").modules, "ray", None)  # as if Ray were not installed
    code, out, err = project.cli("run", "--rerun", "off", "--executor", "ray")
    assert code == 2 and 'pip install -e ".[ray]"' in err
    assert not (project.root / "outputs" / "t").exists()  # nothing ran
