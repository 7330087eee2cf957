"""Killed stages leave no partial cache entry; two runs at once are serialized by the lock."""

import os
import signal
import subprocess
import sys
import time

from conftest import REPO

SLOW = '''
"""Test kind: writes a file in two halves, pausing in between while MODE=slow."""
import os
import time
from dataclasses import dataclass


@dataclass
class Params:
    size_mb: int = 4
    """Size of the file written."""


def run(ctx, p):
    half = b"x" * (p.size_mb << 19)
    with open(ctx.out / "big.bin", "wb") as f:
        f.write(half)
        f.flush()
        if os.environ.get("MODE") == "slow":
            open(os.environ["HALFWAY"], "w").close()
            deadline = time.time() + 60
            while not os.path.exists(os.environ["RELEASE"]) and time.time() < deadline:
                time.sleep(0.05)
        f.write(half)
    (ctx.out / "done.txt").write_text("ok")
'''

STAGES = """
[pipeline]
name = "t"

[stages.first]
kind = "kinds.counter"

[stages.slow]
kind = "kinds.slow"
inputs = ["first"]
"""


def _start(project, mode: str, *args: str, stderr=None) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=f"{project.root}{os.pathsep}{REPO}", MODE=mode,
               HALFWAY=str(project.root / "halfway"), RELEASE=str(project.root / "release"),
               PYTHONDONTWRITEBYTECODE="1")
    # Ctrl-C as a terminal delivers it: a test run started in the background (`.ci/run &`) hands
    # its children SIGINT ignored, and Python then never raises KeyboardInterrupt.
    return subprocess.Popen([sys.executable, "-m", "pipeline", "run", "--rerun", "off", *args],
                            cwd=project.root, env=env, stdout=subprocess.PIPE,
                            stderr=stderr or subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _wait_for(path, proc, timeout=60.0):
    deadline = time.time() + timeout
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, f"{path} never appeared"
        time.sleep(0.02)


def _setup(project):
    project.write("kinds/slow.py", SLOW)
    project.stages(STAGES)
    return project.root / "outputs"


def test_sigkill_halfway_leaves_no_partial_entry_and_next_run_recovers(project):
    outputs = _setup(project)
    proc = _start(project, "slow")
    _wait_for(project.root / "halfway", proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)

    # The half-written folder exists only under tmp/; nothing of it is in the cache.
    partial = [p for p in (outputs / "tmp").iterdir() if p.name.startswith("slow-")]
    assert len(partial) == 1 and (partial[0] / "big.bin").stat().st_size == 2 << 20
    assert not (outputs / "t" / "slow").exists()
    entries = {p.resolve().name for p in (outputs / "cache").iterdir()}
    assert len(entries) == 1 and (outputs / "t" / "first").resolve().name in entries
    assert len(list((outputs / "objects").iterdir())) == 1
    code, out, _ = project.cli("status")
    assert "stale    slow" in out and "never run" in out

    proc = _start(project, "fast")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "ended without releasing the lock; taking over" in err
    assert (outputs / "t" / "slow" / "big.bin").stat().st_size == 4 << 20
    assert (outputs / "t" / "slow" / "done.txt").read_text() == "ok"
    assert not any((outputs / "tmp").iterdir())
    assert "first" not in project.log.read_text().split()[1:]  # first stayed cached


def test_ctrl_c_keeps_the_previous_artifact(project):
    outputs = _setup(project)
    proc = _start(project, "fast")
    assert proc.wait(timeout=120) == 0
    before = os.readlink(outputs / "t" / "slow")
    proc = _start(project, "slow", "--force", "slow")
    _wait_for(project.root / "halfway", proc)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert os.readlink(outputs / "t" / "slow") == before
    assert (outputs / "t" / "slow" / "big.bin").stat().st_size == 4 << 20
    assert not any((outputs / "tmp").iterdir())


def test_second_run_waits_for_the_lock_or_names_the_holder(project):
    _setup(project)
    holder = _start(project, "slow")
    _wait_for(project.root / "halfway", holder)

    impatient = _start(project, "fast", "--lock-timeout", "0.5")
    out, err = impatient.communicate(timeout=60)
    assert impatient.returncode == 3
    assert f"locked by pid {holder.pid}" in err and "gave up after 0.5 s" in err

    log = open(project.root / "waiter.err", "w")
    waiter = _start(project, "fast", "--lock-timeout", "60", stderr=log)
    deadline = time.time() + 30
    while "waiting for" not in (project.root / "waiter.err").read_text():
        assert time.time() < deadline and waiter.poll() is None
        time.sleep(0.05)
    assert f"pid {holder.pid}" in (project.root / "waiter.err").read_text()
    (project.root / "release").touch()
    assert holder.wait(timeout=60) == 0
    assert waiter.wait(timeout=60) == 0
    log.close()
    assert "nothing to do" in (project.root / "waiter.err").read_text()
