"""`pipeline run --executor ray`: every stage whose inputs are ready runs as a Ray task, side by
side, on a local Ray instance or a cluster (`--address`).

This process still decides what is stale and still promotes each finished folder into the cache;
a task only runs its stage into a folder of its own. So the outputs folder must be one path that
every node reaches (on one machine it is; on a cluster, a shared filesystem mounted at the same
path). Each task asks for what its stage's kind declares (`resources(params, device)` in the
kind's module: the train and depth stages a GPU when the device is cuda), else one CPU.

Failures: a stage that raises is reported as failed with its error, like the local executor. A
task whose worker dies (killed, out of memory) is retried once by Ray, in a fresh folder; if it
dies again the stage is reported as failed. Nothing a dead attempt wrote is cached: only the
folder of an attempt that returned is promoted, and the rest of the task's scratch is removed.

Rerun: every task logs into the run's recording (one recording id across processes): with
`--rerun connect`/`spawn` straight to the viewer, with `--rerun save` into a file of its own that
is merged into the run's .rrd when the run ends.
"""

from __future__ import annotations

import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from pipeline.engine.errors import UserError
from pipeline.engine.executors import Executor, Outcome, StageTask, failure, run_stage

ATTEMPT = "attempt-"


def _attempt_folder(scratch: Path) -> tuple[Path, int]:
    """A new folder for this attempt in the task's scratch folder, and its number (1, 2, ...)."""
    n = 1 + sum(1 for p in scratch.iterdir() if p.name.startswith(ATTEMPT))
    while True:
        folder = scratch / f"{ATTEMPT}{n}"
        try:
            folder.mkdir()
            return folder, n
        except FileExistsError:
            n += 1


def _run_task(root: str, payload: bytes, scratch: str, rerun: dict | None) -> dict:
    """Body of the Ray task: the stage into a fresh attempt folder. Returns a plain dict; a
    stage's exception is returned, not raised (Ray retries only a dead worker). The StageTask
    comes pickled, to be unpickled once the stages file's folder is importable: its parameters
    may be a dataclass of the stages file's own kinds (`kind = "kinds.x"`)."""
    from pipeline.engine.viz import Recording, RerunMode

    if root not in sys.path:
        sys.path.insert(0, root)
    task: StageTask = pickle.loads(payload)
    out, attempt = _attempt_folder(Path(scratch))
    recording = None
    try:
        if rerun is not None:  # save mode: this attempt's own file beside the scratch folder, merged later
            part = Path(scratch).parent / f"{Path(scratch).name}-{attempt}.rrd"
            recording = Recording(RerunMode(rerun["kind"], rerun["arg"]), rerun["application_id"], part,
                                  rerun["recording_id"])
            log = recording.stage(task.name)
        else:
            from pipeline.engine.viz import StageLog

            log = StageLog(None, task.name)
        timings = run_stage(task, out, log, None)
        return {"out": str(out), "timings": timings, "attempt": attempt}
    except Exception as e:  # noqa: BLE001 - reported by the engine, not retried
        f = failure(e)
        shutil.rmtree(out, ignore_errors=True)
        return {"out": None, "error": f.error, "trace": f.trace, "refused": f.refused, "attempt": attempt}
    finally:
        if recording is not None:
            recording.close()


class RayExecutor(Executor):
    def __init__(self, address: str | None = None, recording=None):
        try:
            import ray
        except ImportError:
            raise UserError('--executor ray: Ray is not installed; install it with pip install -e ".[ray]"') from None
        self.ray = ray
        self._started_here = False
        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
            if address:
                kw["address"] = address
            try:
                ray.init(**kw)
            except Exception as e:  # noqa: BLE001 - a cluster that cannot be reached is the user's to fix
                where = f"the Ray cluster at {address}" if address else "a local Ray instance"
                raise UserError(f"--executor ray: could not start or reach {where}: {type(e).__name__}: {e}") from None
            self._started_here = True
        self._remote = ray.remote(max_retries=1, retry_exceptions=False)(_run_task)
        self._rerun = None
        self._parts: list[Path] = []
        self._recording = recording
        if recording is not None and recording.mode.kind != "off":
            self._rerun = {"kind": "connect" if recording.mode.kind == "spawn" else recording.mode.kind,
                           "arg": recording.mode.arg if recording.mode.kind == "connect" else None,
                           "application_id": recording.application_id, "recording_id": recording.recording_id}
        self._scratch: dict[Any, Path] = {}

    def start(self, task: StageTask, resources: dict[str, float], store, recording, progress):
        """Submit the stage; its handle for wait()."""
        if self._rerun is not None and self._rerun["kind"] == "connect":
            recording._open()  # the viewer must be up (spawn) before a task connects to it
        scratch = store.new_tmp(task.name)
        if self._rerun is not None and self._rerun["kind"] == "save":
            self._parts.append(scratch)
        options = {"num_cpus": resources.get("num_cpus", 1), "num_gpus": resources.get("num_gpus", 0)}
        ref = self._remote.options(**options).remote(str(task.root), pickle.dumps(task), str(scratch), self._rerun)
        self._scratch[ref] = scratch
        return ref

    def wait(self, running: dict[str, Any]) -> tuple[str, Outcome]:
        """Block until one of the running stages ends; (its name, how it ended)."""
        by_ref = {ref: name for name, ref in running.items()}
        done, _ = self.ray.wait(list(by_ref), num_returns=1)
        ref = done[0]
        scratch = self._scratch.pop(ref)
        errors = self.ray.exceptions
        try:
            r = self.ray.get(ref)
        except errors.RayTaskError as e:  # the task's own code raised outside the stage (not retried)
            cause = getattr(e, "cause", None) or e
            return by_ref[ref], Outcome(None, error=f"its Ray task failed: {type(cause).__name__}: {cause}",
                                        scratch=scratch)
        except errors.RayError as e:  # the worker died on both tries, or Ray lost the task
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            return by_ref[ref], Outcome(None, error=f"its Ray worker died on both tries ({type(e).__name__}: {first})",
                                        scratch=scratch)
        note = f"its first Ray worker died; attempt {r['attempt']} ran it" if r["attempt"] > 1 else None
        if r["out"] is None:
            return by_ref[ref], Outcome(None, error=r["error"], trace=r["trace"], refused=r["refused"], note=note,
                                        scratch=scratch)
        return by_ref[ref], Outcome(Path(r["out"]), r["timings"], note=note, scratch=scratch)

    def close(self) -> None:
        """Merge the tasks' Rerun files into the run's recording; stop a Ray instance started here."""
        self._merge_recordings()
        if self._started_here:
            self.ray.shutdown()

    def _merge_recordings(self) -> None:
        if not self._parts or self._recording is None:
            return
        parts = sorted(p for s in self._parts for p in s.parent.glob(f"{s.name}-*.rrd"))
        if not parts:
            return
        opened = self._recording.file is not None  # this process logged too (else the file is an older run's)
        main = self._recording.save_file
        self._recording.close()
        inputs = ([str(main)] if opened and main.exists() else []) + [str(p) for p in parts]
        merged = main.with_name(main.stem + ".merging.rrd")
        cmd = [sys.executable, "-m", "rerun", "rrd", "merge", "-o", str(merged), *inputs]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0 or not merged.exists():
            keep = main.with_suffix(".parts")
            keep.mkdir(exist_ok=True)
            for p in parts:
                shutil.move(str(p), keep / p.name)
            print(f"warning: could not merge the tasks' recordings into {main} ({r.stderr.strip()[-300:]}); they are "
                  f"in {keep}/ (same recording id: open them with `rerun {main} {keep}/*.rrd`)", file=sys.stderr)
            return
        os.replace(merged, main)
        self._recording.file = main
        for p in parts:
            p.unlink(missing_ok=True)
