"""The StageContext every stage's `run(ctx, params)` receives."""

from __future__ import annotations

import json
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, TypeVar

import numpy as np

from pipeline.engine.artifacts import NONE, Input, listed, outputs_of
from pipeline.engine.errors import UserError
from pipeline.engine.progress import RunProgress, Task
from pipeline.engine.viz import StageLog

T = TypeVar("T")


@dataclass(frozen=True)
class InputArtifact:
    """One upstream stage instance's artifact folder."""

    name: str
    """Instance name, e.g. 'depth@threshold=15'."""
    path: Path
    labels: dict[str, Any]
    """Its matrix values, e.g. {'threshold': 15}."""
    kind: str = ""
    module: str = ""
    """Its kind's module, whose OUTPUTS declare what the folder holds."""


@dataclass
class StageContext:
    name: str
    """This instance's name (e.g. 'depth@threshold=15')."""
    kind: str
    out: Path
    """Where the stage writes its artifacts: a temporary folder, promoted when `run` returns."""
    root: Path
    """The stages file's folder; relative paths in parameters are taken from here."""
    seed: int
    """The pipeline seed ([pipeline] seed)."""
    device: str
    """The configured device: 'auto', 'cpu' or 'cuda'."""
    log: StageLog
    """Rerun logging for this stage, under /<stage name>/."""
    labels: dict[str, Any] = field(default_factory=dict)
    """This instance's matrix values."""
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds spent on named parts of the work. Kept in the entry's manifest (shown by
    `pipeline show`), not in the artifact, so that timing noise never changes the output
    digest and early cutoff still works."""
    _inputs: dict[str, list[InputArtifact]] = field(default_factory=dict)
    _progress: RunProgress | None = None

    @property
    def input_names(self) -> list[str]:
        """The entries of this stage's `inputs`, in order."""
        return list(self._inputs)

    def inputs(self, ref: str) -> list[InputArtifact]:
        """All instances behind one entry of `inputs` (a matrix stage gives several)."""
        if ref not in self._inputs:
            raise KeyError(f"stage {self.name} has no input {ref!r} (its inputs: {', '.join(self._inputs) or 'none'})")
        return self._inputs[ref]

    def input(self, ref: str) -> Path:
        """The artifact folder of a single-instance input."""
        found = self.inputs(ref)
        if len(found) != 1:
            raise ValueError(f"input {ref!r} of stage {self.name} has {len(found)} instances; use ctx.inputs({ref!r})")
        return found[0].path

    def upstream(self) -> list[Input]:
        """Every input instance, in the order of `inputs`, read through its kind's declarations."""
        seen, out = set(), []
        for arts in self._inputs.values():
            for a in arts:
                if a.name not in seen:
                    seen.add(a.name)
                    out.append(Input(a.name, a.kind, a.path, a.labels, outputs_of(a.module) if a.module else NONE))
        return out

    def providers(self, artifact: str) -> list[Input]:
        """The inputs whose kind declares the output `artifact` (e.g. 'model'), in input order."""
        return [i for i in self.upstream() if i.declares(artifact)]

    def provider(self, artifact: str, hint: str) -> Input:
        """The one input that declares `artifact`; a UserError (with `hint`: which stage to list)
        if there is none or more than one."""
        found = self.providers(artifact)
        if len(found) == 1:
            return found[0]
        given = listed(self.upstream())
        if not found:
            raise UserError(f"{self.kind}: no input declares {artifact!r}; {hint} (inputs: {given})")
        raise UserError(f"{self.kind}: {len(found)} inputs declare {artifact!r} ({', '.join(i.name for i in found)}); "
                        f"list one")

    def rng(self) -> np.random.Generator:
        """A generator seeded by the pipeline seed and this stage's name: reproducible, and
        different for each stage and matrix instance."""
        return np.random.default_rng([self.seed, zlib.crc32(self.name.encode())])

    def progress(self, total: float | None, description: str) -> Task:
        """A progress bar for an inner loop: `with ctx.progress(n, "training") as bar: bar.advance()`."""
        return self._progress.task(description, total) if self._progress else Task(None, None)

    def track(self, items: Iterable[T], description: str, total: float | None = None) -> Iterator[T]:
        """Iterate with a progress bar."""
        if self._progress is None:
            yield from items
        else:
            yield from self._progress.track(items, description, total)

    def warn(self, message: str) -> None:
        """A warning line for the user, kept above the progress display (stderr without one)."""
        line = f"warning: {self.name}: {message}"
        if self._progress is not None:
            self._progress.say(line)
        else:
            print(line, file=sys.stderr, flush=True)

    def write_metrics(self, metrics: dict[str, Any], name: str = "metrics.json") -> Path:
        """Write a JSON metrics file into the artifact (shown by `pipeline show`)."""
        path = self.out / name
        path.write_text(json.dumps(metrics, indent=1, sort_keys=True, default=_jsonable))
        return path


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return value.as_posix()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")
