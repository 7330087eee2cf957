"""Running one stage: what it needs (StageTask, picklable), how its run ended (Outcome), and
the Executor interface the runner starts stages through, with the LocalExecutor (each stage in
this process, the default); pipeline.engine.ray_executor.RayExecutor runs them as Ray tasks."""

from __future__ import annotations

import importlib
import traceback
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.engine.artifacts import outputs_of
from pipeline.engine.cache import MANIFEST, Store
from pipeline.engine.errors import UserError
from pipeline.engine.progress import RunProgress
from pipeline.engine.viz import Recording


class MissingOutput(Exception):
    """A stage returned without writing an output its kind declares (a bug in the kind)."""



@dataclass
class StageTask:
    """What one stage instance needs to run in any process: picklable (a Ray task's argument)."""

    name: str
    kind: str
    module: str
    """The kind's module name, imported where the stage runs."""
    params: Any
    root: Path
    seed: int
    device: str
    labels: dict[str, Any]
    inputs: dict[str, list[Any]]
    """ref -> [InputArtifact]"""


def run_stage(task: StageTask, out: Path, log, progress) -> dict[str, float]:
    """Run one stage into the folder `out`; its timings. Raises whatever the stage raises."""
    from pipeline.engine.context import StageContext

    module = importlib.import_module(task.module)
    ctx = StageContext(name=task.name, kind=task.kind, out=out, root=task.root, seed=task.seed, device=task.device,
                       log=log, labels=task.labels, _inputs=task.inputs, _progress=progress)
    module.run(ctx, task.params)
    if (out / MANIFEST).exists():
        raise UserError(f"a stage may not write {MANIFEST} into its artifact folder; the engine owns that name")
    missing = outputs_of(task.module).missing(out, task.params)
    if missing:
        raise MissingOutput(f"stage {task.name} (kind {task.kind}) did not write its declared output "
                            + ", ".join(f"{rel} ({name})" for name, rel in missing))
    return ctx.timings


@dataclass
class Outcome:
    """How a stage's run ended."""

    out: Path | None
    """The finished artifact folder to promote; None if the stage failed."""
    timings: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    """The failure in a line or a few (a UserError's message, else 'Type: message')."""
    trace: str | None = None
    """The traceback to print with it (none for a UserError)."""
    note: str | None = None
    """Said when the stage ends (e.g. that it was retried)."""
    scratch: Path | None = None
    """A folder to remove once `out` is promoted (a Ray task's attempts)."""
    refused: bool = False
    """The stage refused what it was given (a UserError), as opposed to crashing."""


def failure(e: BaseException) -> Outcome:
    if isinstance(e, UserError):  # the stage found a problem with what it was given
        return Outcome(None, error=str(e), refused=True)
    if isinstance(e, MissingOutput):  # the kind's bug, but its line says all there is
        return Outcome(None, error=str(e))
    return Outcome(None, error=f"{type(e).__name__}: {e}".strip(), trace=traceback.format_exc().rstrip())


class Executor(ABC):
    """Where the runner's stages run. `start` begins one stage and returns a handle, or the
    stage's Outcome when it ran it already (an executor that runs stages one at a time in this
    process); `wait` takes the handles still running (stage name -> handle) and returns the
    first to finish with its Outcome; `close` ends what the executor started. Either way the
    runner decides what is stale and promotes what finished."""

    @abstractmethod
    def start(self, task: StageTask, resources: dict[str, float], store: Store, recording: Recording,
              progress: RunProgress) -> Any: ...

    def wait(self, running: dict[str, Any]) -> tuple[str, Outcome]:
        raise NotImplementedError(f"{type(self).__name__} runs each stage in start()")

    def close(self) -> None:
        pass


class LocalExecutor(Executor):
    """Each stage in this process, one after another, as soon as it is reached (the default)."""

    def start(self, task: StageTask, resources: dict[str, float], store: Store, recording: Recording,
              progress: RunProgress) -> Outcome:
        log = recording.stage(task.name)
        tmp = store.new_tmp(task.name)
        try:
            return Outcome(tmp, run_stage(task, tmp, log, progress))
        except KeyboardInterrupt:
            store.discard(tmp)
            raise
        except BaseException as e:  # noqa: BLE001 - a stage's failure is reported, not fatal
            store.discard(tmp)
            return failure(e)
