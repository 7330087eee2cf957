"""What a stage kind writes, declared in one place beside its `Params`, and how others read it.

A kind's module holds `OUTPUTS = Outputs(name=Artifact(...), ...)`. The engine checks after
`run` that every declared output the parameters call for was written (a stage that forgets one
fails, naming it). A consumer chooses its inputs by what they declare, `ctx.providers("model")`,
and reads through the declaration, `inp.read("model")` or `inp.path("model")`, so no stage
module spells another kind's file names.
"""

from __future__ import annotations

import importlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from pipeline.engine.errors import UserError


def read_json(path: Path) -> Any:
    return json.loads(path.read_text())


def read_npy(path: Path):
    import numpy as np

    return np.load(path)


@dataclass(frozen=True)
class Artifact:
    """One file or folder in a stage's artifact folder."""

    path: str
    """Relative to the stage's folder. May hold `{field}`s, filled by `path(**fields)` (a
    checkpoint's `{iteration:05d}`)."""
    about: str
    """What it holds, for `pipeline kinds` and for error messages."""
    read: Callable[[Path], Any] | None = None
    """Its reader: path -> value (None: consumers take the path)."""
    when: Callable[[Any], bool] | None = None
    """Given the stage's Params, whether `run` writes it; None: always."""
    each: Callable[[Any], Iterable[dict[str, Any]]] | None = None
    """For a path with fields: the fields of every copy the Params call for (checked after the run)."""
    optional: bool = False
    """Written only when the inputs allow it (e.g. the scene's truth for its own sensor's view):
    not checked after the run; consumers ask `has` first."""
    camera: str | None = None
    """For a depth image: the name of the artifact holding its camera.json."""

    def resolve(self, **fields: Any) -> str:
        try:
            return self.path.format(**fields)
        except (KeyError, IndexError, ValueError) as e:
            raise ValueError(f"artifact path {self.path!r} needs its fields ({e})") from None


class Outputs:
    """A kind's declared artifacts, by name: `OUTPUTS["model"]`."""

    def __init__(self, **artifacts: Artifact):
        self._artifacts = dict(artifacts)

    def __getitem__(self, name: str) -> Artifact:
        return self._artifacts[name]

    def __contains__(self, name: str) -> bool:
        return name in self._artifacts

    def __iter__(self):
        return iter(self._artifacts)

    def items(self):
        return self._artifacts.items()

    def depth_images(self) -> list[str]:
        """The names of the declared depth images (those that declare their camera)."""
        return [n for n, a in self._artifacts.items() if a.camera]

    def path(self, folder: Path, name: str, **fields: Any) -> Path:
        """Where artifact `name` lives in `folder` (a stage writes its own through this)."""
        return folder / self._artifacts[name].resolve(**fields)

    def expected(self, params: Any) -> list[tuple[str, str]]:
        """(name, relative path) of every output that `params` call for."""
        out = []
        for name, a in self._artifacts.items():
            if a.optional or (a.when is not None and not a.when(params)):
                continue
            for fields in (a.each(params) if a.each is not None else [{}]):
                out.append((name, a.resolve(**fields)))
        return out

    def missing(self, folder: Path, params: Any) -> list[tuple[str, str]]:
        """The expected outputs that `folder` lacks."""
        return [(n, rel) for n, rel in self.expected(params) if not (folder / rel).exists()]


NONE = Outputs()


def outputs_of(module_name: str) -> Outputs:
    """The declaration of the kind whose module is `module_name` (none declared: empty)."""
    module = importlib.import_module(module_name)
    declared = getattr(module, "OUTPUTS", NONE)
    if not isinstance(declared, Outputs):
        raise TypeError(f"{module_name}.OUTPUTS is a {type(declared).__name__}, not pipeline.engine.artifacts.Outputs")
    return declared


def declaring(upstream, artifact: str) -> list:
    """The stages among `upstream` (graph Stage objects, at load) whose kind declares `artifact`."""
    return [s for s in upstream if artifact in outputs_of(s.module.__name__)]


def listed(upstream) -> str:
    """Stages or inputs (anything with a name and a kind) as a message lists them: 'a (scene), b (train)'."""
    return ", ".join(f"{s.name} ({s.kind})" for s in upstream) or "none"


class Input:
    """One upstream stage instance, read through its kind's declared outputs."""

    def __init__(self, name: str, kind: str, folder: Path, labels: dict[str, Any], outputs: Outputs):
        self.name = name
        """Its instance name, e.g. 'depth@threshold=15'."""
        self.kind = kind
        self.folder = folder
        self.labels = labels
        self.outputs = outputs

    def declares(self, artifact: str) -> bool:
        return artifact in self.outputs

    def _artifact(self, artifact: str) -> Artifact:
        if artifact not in self.outputs:
            declared = ", ".join(self.outputs) or "nothing"
            raise UserError(f"input {self.name} (kind {self.kind}) declares no output {artifact!r} (it declares "
                            f"{declared})")
        return self.outputs[artifact]

    def relative(self, artifact: str, **fields: Any) -> str:
        """The artifact's path inside the input's folder, as messages and records name it."""
        return self._artifact(artifact).resolve(**fields)

    def has(self, artifact: str, **fields: Any) -> bool:
        return artifact in self.outputs and (self.folder / self.relative(artifact, **fields)).exists()

    def path(self, artifact: str, **fields: Any) -> Path:
        """The artifact's path; a UserError naming it if the stage did not write it."""
        rel = self.relative(artifact, **fields)
        path = self.folder / rel
        if not path.exists():
            raise UserError(f"input {self.name} (kind {self.kind}) has no {rel} "
                            f"({self._artifact(artifact).about})")
        return path

    def read(self, artifact: str, **fields: Any) -> Any:
        """The artifact read by its declared reader; a one-line UserError if it is unreadable."""
        a = self._artifact(artifact)
        path = self.path(artifact, **fields)
        if a.read is None:
            return path
        try:
            return a.read(path)
        except (OSError, ValueError, KeyError, TypeError, EOFError) as e:
            raise UserError(f"input {self.name}: {a.resolve(**fields)} is not readable as {a.about} "
                            f"({type(e).__name__}: {e})") from None

    def __repr__(self) -> str:
        return f"Input({self.name!r}, kind={self.kind!r})"
