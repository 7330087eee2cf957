"""The artifact store under the outputs folder.

    outputs/
      objects/<id>/          a stage's artifact folder, immutable once promoted
      cache/<key>            symlink -> ../objects/<id>: the entry for one cache key
      <pipeline>/<stage>     symlink -> ../cache/<key>: what each stage currently points to
      <pipeline>/.state/     the last run of each stage (ok or failed, and why)
      tmp/                   folders stages are writing into; never read as results
      .digests.sqlite        remembered file digests (see hashing.py)
      .lock                  one lock per outputs folder (see lock.py)

A stage writes into tmp/; on success its folder is renamed into objects/ and the cache entry
is switched to it with one atomic symlink replacement. A crash at any point leaves the
previous entry whole: the worst left behind is an unreferenced folder that `clean` removes.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from pipeline.hashing import combine, file_digest, walk_files

SCHEMA_VERSION = 1
"""Bump when the engine changes what a key means or how artifacts are laid out."""
MANIFEST = ".pipeline.json"
RESERVED = {"objects", "cache", "tmp"}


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
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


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
            return Path(os.readlink(self.root / pipeline / stage)).name
        except OSError:
            return None

    def set_pointer(self, pipeline: str, stage: str, key: str) -> None:
        _atomic_symlink(f"../cache/{key}", self.root / pipeline / stage)

    def state(self, pipeline: str, stage: str) -> dict[str, Any] | None:
        try:
            return json.loads((self.root / pipeline / ".state" / f"{stage}.json").read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def set_state(self, pipeline: str, stage: str, **state: Any) -> None:
        state.setdefault("time", time.time())
        atomic_write_text(self.root / pipeline / ".state" / f"{stage}.json", json.dumps(state, indent=1))

    # -- housekeeping ---------------------------------------------------------------------------

    def clear_tmp(self) -> int:
        """Remove folders left by interrupted stages (call only while holding the lock)."""
        n = 0
        if self.tmp.is_dir():
            for child in self.tmp.iterdir():
                shutil.rmtree(child, ignore_errors=True) if child.is_dir() else child.unlink(missing_ok=True)
                n += 1
        return n

    def pipelines(self) -> list[Path]:
        if not self.root.is_dir():
            return []
        return [p for p in sorted(self.root.iterdir())
                if p.is_dir() and not p.is_symlink() and p.name not in RESERVED and not p.name.startswith(".")]

    def clean(self, pipeline: str, stages: set[str], dry_run: bool = False) -> dict[str, int]:
        """Drop entries that no stage points to.

        Pointers of `pipeline` to stages no longer in its stages file are dropped first;
        other pipelines' pointers (other stages files sharing this outputs folder) are kept.
        """
        report = {"pointers": 0, "entries": 0, "objects": 0, "bytes": 0, "tmp": 0}
        referenced: set[str] = set()
        for pdir in self.pipelines():
            for link in pdir.iterdir():
                if not link.is_symlink():
                    continue
                if pdir.name == pipeline and link.name not in stages:
                    report["pointers"] += 1
                    if not dry_run:
                        link.unlink()
                        (pdir / ".state" / f"{link.name}.json").unlink(missing_ok=True)
                    continue
                referenced.add(Path(os.readlink(link)).name)
        live_objects: set[str] = set()
        if self.cache.is_dir():
            for link in self.cache.iterdir():
                if link.name in referenced:
                    try:
                        live_objects.add(Path(os.readlink(link)).name)
                    except OSError:
                        pass
                    continue
                report["entries"] += 1
                if not dry_run:
                    link.unlink(missing_ok=True)
        if self.objects.is_dir():
            for obj in self.objects.iterdir():
                if obj.name in live_objects:
                    continue
                report["objects"] += 1
                report["bytes"] += tree_size(obj)
                if not dry_run:
                    shutil.rmtree(obj, ignore_errors=True)
        if self.tmp.is_dir():
            for child in self.tmp.iterdir():
                report["tmp"] += 1
                report["bytes"] += tree_size(child)
        if not dry_run:
            self.clear_tmp()
        return report
