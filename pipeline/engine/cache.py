"""The artifact store under the outputs folder.

    outputs/
      .pipeline-outputs      the marker: this folder was made by the engine
      objects/<id>/          a stage's artifact folder, immutable once promoted
      cache/<key>            symlink -> ../objects/<id>: the entry for one cache key
      <pipeline>/<stage>     symlink -> ../cache/<key>: what each stage currently points to
      <pipeline>/.stages-file  which stages file owns these pointers (one file a pipeline folder)
      <pipeline>/.state/     the last run of each stage (ok or failed, and why)
      tmp/                   folders stages are writing into; never read as results
      .digests.sqlite        remembered file digests (see hashing.py)
      .lock                  one lock per outputs folder (see lock.py)

A stage writes into tmp/; on success its folder is renamed into objects/ and the cache entry
is switched to it with one atomic symlink replacement. A crash at any point leaves the
previous entry whole: the worst left behind is an unreferenced folder that `clean` removes.

The engine writes nothing outside the outputs folder and deletes only what it made: a folder
it did not create (no marker) is refused while it holds files, a stage instance's name becomes
a file name only through `instance_file` (no '/', no '..', bounded length), and `clean` and
`clear_tmp` remove only entries with the engine's own naming.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from pipeline.engine.hashing import combine, file_digest, walk_files

SCHEMA_VERSION = 1
"""Bump when the engine changes what a key means or how artifacts are laid out."""
MANIFEST = ".pipeline.json"
RESERVED = {"objects", "cache", "tmp"}
MARKER = ".pipeline-outputs"
"""Names the outputs folder as the engine's; written when the engine creates (or first fills) it."""
OWNER = ".stages-file"
"""In a pipeline folder: the stages file whose pointers it holds, relative to the outputs folder."""

KEY_NAME = re.compile(r"[0-9a-f]{32}")
OBJECT_NAME = re.compile(r"[0-9a-f]{16}-[0-9a-f]{8}")
TMP_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}-[0-9a-f]{12}(-[0-9]+\.rrd)?")
HALF_WRITTEN = re.compile(r"\..+\.[0-9a-f]{8}\.(tmp|lnk)")
"""What an atomic write or link swap killed halfway leaves beside its target."""
POINTER_TARGET = re.compile(r"\.\./cache/([0-9a-f]{32})")
_PLAIN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.,=@+-]*")
_MAX_FILE_NAME = 160


def instance_file(name: str) -> str:
    """The file name that holds a stage instance's pointer and state: the name itself where it
    is plain (`depth@threshold=15`), else every other character %-escaped (`/`, `..` and
    control characters never reach the file system), and a long name cut and suffixed with a
    digest of the whole, so that every instance name gets its own short file name."""
    if _PLAIN.fullmatch(name) and len(name) <= _MAX_FILE_NAME:
        return name
    escaped = "".join(c if _PLAIN.fullmatch(c) or c in ".,=@+-" else "".join(f"%{b:02X}" for b in c.encode())
                      for c in name)
    digest = hashlib.blake2b(name.encode("utf-8", "surrogatepass"), digest_size=6).hexdigest()
    return escaped[: _MAX_FILE_NAME - 13] + "~" + digest


def atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _atomic_symlink(target: str, link: Path) -> None:
    link.parent.mkdir(parents=True, exist_ok=True)
    tmp = link.with_name(f".{link.name}.{uuid.uuid4().hex[:8]}.lnk")
    os.symlink(target, tmp)
    os.replace(tmp, link)


def _safe(name: str) -> str:
    return "".join(c if c.isascii() and (c.isalnum() or c in "-_") else "_" for c in name)[:64]


def tree_size(path: Path) -> int:
    return sum(p.stat().st_size for _, p in walk_files(path)) if path.is_dir() else 0


class Store:
    def __init__(self, outputs: Path):
        self.root = outputs
        self.objects = outputs / "objects"
        self.cache = outputs / "cache"
        self.tmp = outputs / "tmp"

    # -- entries ------------------------------------------------------------------------------

    def entry(self, key: str) -> Path | None:
        """The artifact folder of a cache key, if a complete one exists."""
        link = self.cache / key
        try:
            target = link.resolve(strict=True)
        except (FileNotFoundError, RuntimeError, OSError):
            return None
        return target if (target / MANIFEST).is_file() else None

    def manifest(self, key: str) -> dict[str, Any] | None:
        folder = self.entry(key)
        if folder is None:
            return None
        try:
            return json.loads((folder / MANIFEST).read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def problems(self, key: str, digest_of: Callable[[Path], str] = file_digest) -> list[str]:
        """Why an entry can no longer be trusted: files deleted or changed since promotion.

        A file whose size is unchanged but whose mtime moved (a copy without -p, a touch) is
        re-hashed, through `digest_of`, rather than condemned.
        """
        folder = self.entry(key)
        man = self.manifest(key)
        if folder is None or man is None:
            return ["its artifact folder is gone"]
        out = []
        for rel, (size, mtime_ns, _digest) in man.get("files", {}).items():
            try:
                st = (folder / rel).stat()
            except FileNotFoundError:
                out.append(f"artifact file {rel} was deleted")
                continue
            if st.st_size != size or (st.st_mtime_ns != mtime_ns and digest_of(folder / rel) != _digest):
                out.append(f"artifact file {rel} was modified")
        return out

    def new_tmp(self, stage: str) -> Path:
        self.tmp.mkdir(parents=True, exist_ok=True)
        folder = self.tmp / f"{_safe(stage)}-{uuid.uuid4().hex[:12]}"
        folder.mkdir()
        return folder

    def discard(self, folder: Path) -> None:
        shutil.rmtree(folder, ignore_errors=True)

    def promote(self, folder: Path, key: str, manifest: dict[str, Any]) -> tuple[Path, dict[str, Any]]:
        """Hash a finished tmp folder, write its manifest, and make it the entry for `key`."""
        files = {}
        for rel, p in walk_files(folder):
            digest = file_digest(p)
            st = p.stat()
            files[rel] = [st.st_size, st.st_mtime_ns, digest]
        manifest = dict(manifest, key=key, files=files,
                        output=combine({rel: f[2] for rel, f in files.items()}))
        atomic_write_text(folder / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
        self.objects.mkdir(parents=True, exist_ok=True)
        final = self.objects / f"{key[:16]}-{uuid.uuid4().hex[:8]}"
        os.rename(folder, final)
        _atomic_symlink(f"../objects/{final.name}", self.cache / key)
        return final, manifest

    # -- per-pipeline pointers and run state ----------------------------------------------------

    def pointer(self, pipeline: str, stage: str) -> str | None:
        """The cache key a stage last produced, or None if it never ran to completion."""
        try:
            m = POINTER_TARGET.fullmatch(os.readlink(self.pointer_path(pipeline, stage)))
        except OSError:
            return None
        return m.group(1) if m else None

    def pointer_path(self, pipeline: str, stage: str) -> Path:
        """Where a stage instance's pointer lives (`<pipeline>/<instance_file(stage)>`)."""
        return self.root / pipeline / instance_file(stage)

    def set_pointer(self, pipeline: str, stage: str, key: str) -> None:
        _atomic_symlink(f"../cache/{key}", self.pointer_path(pipeline, stage))

    def _state_path(self, pipeline: str, stage: str) -> Path:
        return self.root / pipeline / ".state" / f"{instance_file(stage)}.json"

    def state(self, pipeline: str, stage: str) -> dict[str, Any] | None:
        try:
            return json.loads(self._state_path(pipeline, stage).read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def set_state(self, pipeline: str, stage: str, **state: Any) -> None:
        state.setdefault("time", time.time())
        atomic_write_text(self._state_path(pipeline, stage), json.dumps(state, indent=1))

    # -- the outputs folder and its pipeline folders --------------------------------------------

    def check_folder(self) -> str | None:
        """Why the outputs folder may not be used, or None: it must be absent, empty, or made
        by the engine (holding the marker)."""
        if not self.root.exists():
            return None
        if not self.root.is_dir():
            return f"{self.root} is a file, not a folder"
        if (self.root / MARKER).is_file():
            return None
        try:
            if next(os.scandir(self.root), None) is None:
                return None
        except OSError as e:
            return f"{self.root} cannot be read: {e.strerror}"
        return (f"{self.root} holds files but was not made by the pipeline (it has no {MARKER} marker); "
                f"name a new or empty folder")

    def create(self) -> None:
        """Make the outputs folder (checked by `check_folder`) and its marker."""
        self.root.mkdir(parents=True, exist_ok=True)
        if not (self.root / MARKER).is_file():
            atomic_write_text(self.root / MARKER, "This folder is a dexnerf-pipeline artifact cache; "
                              "`pipeline clean` prunes it and deleting it whole loses only cached results.\n")

    def owner(self, pipeline: str) -> Path | None:
        """The stages file that owns a pipeline folder's pointers (None: not recorded)."""
        try:
            rel = json.loads((self.root / pipeline / OWNER).read_text())["file"]
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return (self.root / rel).resolve() if isinstance(rel, str) else None

    def check_owner(self, pipeline: str, file: Path) -> str | None:
        """Why stages file `file` may not use pipeline folder `pipeline`, or None. A folder is
        owned by the first stages file that ran in it; another file of the same name (two
        `stages.toml` without [pipeline] name) would overwrite its pointers, and its `clean`
        would delete the other's artifacts. An owner that no longer exists hands the folder on
        (the stages file was renamed or moved)."""
        owner = self.owner(pipeline)
        if owner is None or owner == file.resolve() or not owner.exists():
            return None
        return (f"{self.root / pipeline} holds the results of another stages file, {owner}; "
                f"give this one its own [pipeline] name")

    def claim(self, pipeline: str, file: Path) -> None:
        """Record `file` as the owner of the pipeline folder (after `check_owner`)."""
        if self.owner(pipeline) != file.resolve():
            rel = os.path.relpath(file.resolve(), self.root.resolve())
            atomic_write_text(self.root / pipeline / OWNER, json.dumps({"file": rel}))

    # -- housekeeping ---------------------------------------------------------------------------

    def _tmp_entries(self) -> list[Path]:
        """What interrupted runs left: in tmp/, only names the engine gives (`new_tmp`, and a
        Ray task's recordings beside its folder); beside the pointers, states, cache entries
        and the marker, the temporary files of a write that was killed halfway."""
        out = []
        if self.tmp.is_dir() and not self.tmp.is_symlink():
            out += [c for c in sorted(self.tmp.iterdir()) if TMP_NAME.fullmatch(c.name)]
        pipelines = self.pipelines()
        folders = [self.root, self.cache, *pipelines, *(p / ".state" for p in pipelines)]
        for folder in folders:
            if folder.is_dir() and not folder.is_symlink():
                out += [c for c in sorted(folder.iterdir()) if HALF_WRITTEN.fullmatch(c.name) and not c.is_dir()]
        return out

    def clear_tmp(self) -> int:
        """Remove folders left by interrupted stages (call only while holding the lock)."""
        entries = self._tmp_entries()
        for child in entries:
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child, ignore_errors=True)
            else:
                child.unlink(missing_ok=True)
        return len(entries)

    def pipelines(self) -> list[Path]:
        if not self.root.is_dir():
            return []
        return [p for p in sorted(self.root.iterdir())
                if p.is_dir() and not p.is_symlink() and p.name not in RESERVED and not p.name.startswith(".")]

    def clean(self, pipeline: str, file: Path, stages: set[str], dry_run: bool = False) -> dict[str, int]:
        """Drop entries that no stage points to.

        Pointers of `pipeline` to stages no longer in its stages file `file` are dropped first,
        where `file` owns the pipeline folder; every other pointer in the folder (other stages
        files sharing this outputs folder) is kept, and so is what it names.
        """
        report = {"pointers": 0, "entries": 0, "objects": 0, "bytes": 0, "tmp": 0}
        referenced: set[str] = set()
        live_files = {instance_file(s) for s in stages}
        for pdir in self.pipelines():
            mine = pdir.name == pipeline and self.owner(pipeline) == file.resolve()
            for link in pdir.iterdir():
                try:
                    m = POINTER_TARGET.fullmatch(os.readlink(link)) if link.is_symlink() else None
                except OSError:
                    m = None
                if m is None:
                    continue
                if mine and link.name not in live_files:
                    report["pointers"] += 1
                    if not dry_run:
                        link.unlink()
                        (pdir / ".state" / f"{link.name}.json").unlink(missing_ok=True)
                    continue
                referenced.add(m.group(1))
        live_objects: set[str] = set()
        if self.cache.is_dir() and not self.cache.is_symlink():
            for link in self.cache.iterdir():
                if not (KEY_NAME.fullmatch(link.name) and link.is_symlink()):
                    continue
                if link.name in referenced:
                    try:
                        live_objects.add(Path(os.readlink(link)).name)
                    except OSError:
                        pass
                    continue
                report["entries"] += 1
                if not dry_run:
                    link.unlink(missing_ok=True)
        if self.objects.is_dir() and not self.objects.is_symlink():
            for obj in self.objects.iterdir():
                if obj.name in live_objects or not OBJECT_NAME.fullmatch(obj.name) or obj.is_symlink():
                    continue
                report["objects"] += 1
                report["bytes"] += tree_size(obj)
                if not dry_run:
                    shutil.rmtree(obj, ignore_errors=True)
        for child in self._tmp_entries():
            report["tmp"] += 1
            report["bytes"] += tree_size(child)
        if not dry_run:
            self.clear_tmp()
        return report
