"""The live progress display and the inner-loop API stages use."""

import io

from pipeline.engine.progress import RunProgress


def test_live_display_tracks_stages_and_inner_loops():
    with RunProgress(live=True) as progress:
        progress._progress.console.file = io.StringIO()
        progress.stage_started("train", 1, 2, "never run")
        assert [x for x in progress.track(range(5), "iterations")] == [0, 1, 2, 3, 4]
        with progress.task("views", total=3) as bar:
            bar.advance(3)
            assert progress._progress.tasks[-1].completed == 3
        seconds = progress.stage_finished("train", 1, 2, "done")
        assert seconds >= 0 and len(progress._progress.tasks) == 0


def test_plain_mode_prints_one_line_per_stage_event(capsys):
    with RunProgress(live=False) as progress:
        progress.stage_started("depth@threshold=15", 3, 7)
        assert list(progress.track([1, 2], "rendering")) == [1, 2]
        progress.stage_finished("depth@threshold=15", 3, 7, "done")
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "[3/7] depth@threshold=15 ..." and err[1].startswith("[3/7] depth@threshold=15 done in")


def test_plain_mode_reports_a_long_inner_loop_now_and_then(capsys, monkeypatch):
    import pipeline.engine.progress as P

    clock = iter(range(0, 1000, 10))  # each call to the clock: 10 s later
    monkeypatch.setattr(P.time, "monotonic", lambda: next(clock))
    with RunProgress(live=False) as progress:
        with progress.task("training", total=8) as bar:
            for _ in range(8):
                bar.advance()
    lines = capsys.readouterr().err.splitlines()
    assert lines and all(l.startswith("  training: ") for l in lines)
    assert len(lines) == 2  # one line per 30 s of the 80 s, not one per step
    assert lines[0] == "  training: 3/8 (38 %), 30 s"


def test_process_seconds_counts_from_the_process_start():
    """A stage's line gives the time since the process started: a process that slept half a
    second before importing the engine reports at least that."""
    import subprocess
    import sys

    code = ("import time; time.sleep(0.5); from pipeline.engine.progress import process_seconds; "
            "print(process_seconds())")
    seconds = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert 0.5 <= seconds < 30
