"""Digests of files and folders, each file hashed once: (path, size, mtime, inode) -> digest.

Large inputs are the usual cause of slow no-op runs in other tools (a GB of images hashed on
every status), so digests are remembered in a small SQLite table in the outputs folder and a
file is read again only when its stat changes.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import stat
import sys
import time
from pathlib import Path
from typing import Any, Callable

try:
    import xxhash

    _fast_hash = xxhash.xxh3_128
except ImportError:  # a bare GPU machine may lack xxhash; blake2b is slower but always there
    def _fast_hash():
        return hashlib.blake2b(digest_size=16)

CHUNK = 8 << 20
MAX_INPUT_FILES = 100_000
"""Files an input path (a parameter the stage reads) may hold."""
MAX_INPUT_BYTES = 64 << 30
"""Bytes an input path may hold."""


def input_problem(path: Path, outputs: Path | None = None) -> str | None:
    """Why `path` cannot be a stage's input, or None. It must be a regular file or a folder of
    at most MAX_INPUT_FILES regular files and MAX_INPUT_BYTES, not holding the outputs folder
    (whose contents change as the stage runs); the walk stops at the first limit passed."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return f"no such file or folder: {path}"
    except OSError as e:
        return f"cannot read {path}: {e.strerror}"
    if stat.S_ISREG(st.st_mode):
        return None if st.st_size <= MAX_INPUT_BYTES else f"{path} is over {MAX_INPUT_BYTES >> 30} GiB"
    if not stat.S_ISDIR(st.st_mode):
        return f"{path} is not a regular file or folder"
    if outputs is not None and (outputs == Path(path).resolve() or Path(path).resolve() in outputs.parents):
        return f"{path} holds the outputs folder {outputs}; name the folder of the inputs themselves"
    files, size, todo = 0, 0, [str(path)]
    while todo:
        try:
            entries = list(os.scandir(todo.pop()))
        except OSError as e:
            return f"cannot read {e.filename}: {e.strerror}"
        for entry in entries:
            try:
                if entry.is_dir(follow_symlinks=False):
                    todo.append(entry.path)
                    continue
                est = entry.stat()
            except OSError as e:
                return f"cannot read {entry.path}: {e.strerror}"
            if stat.S_ISDIR(est.st_mode):
                continue  # a link to a folder: not followed, as walk_files does not
            if not stat.S_ISREG(est.st_mode):
                return f"{entry.path} (in {path}) is not a regular file"
            files += 1
            size += est.st_size
            if files > MAX_INPUT_FILES:
                return f"{path} holds more than {MAX_INPUT_FILES} files"
            if size > MAX_INPUT_BYTES:
                return f"{path} holds more than {MAX_INPUT_BYTES >> 30} GiB"
    return None


class HashProgress:
    """Says how far the hashing of a large input has got, every few seconds once it has taken
    more than a couple (a no-op run over cached digests says nothing)."""

    def __init__(self, label: str, total: Callable[[], int], say=lambda msg: print(msg, file=sys.stderr, flush=True),
                 every: float = 3.0):
        self.label, self.total, self.say, self.every = label, total, say, every
        self.done = 0
        self.started = self.last = time.monotonic()
        self._total: int | None = None

    def advance(self, n: int) -> None:
        self.done += n
        now = time.monotonic()
        if now - self.started > 2.0 and now - self.last >= self.every:
            self.last = now
            if self._total is None:  # sized only once it speaks: a quick digest costs no extra stats
                self._total = self.total()
            self.say(f"  hashing {self.label}: {self.done / 2**30:.1f} of {self._total / 2**30:.1f} GiB, "
                     f"{now - self.started:.0f} s")


def file_digest(path: Path, progress: HashProgress | None = None) -> str:
    """xxh3-128 (blake2b-128 without xxhash) of a file's bytes, streamed."""
    h = _fast_hash()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            h.update(chunk)
            if progress is not None:
                progress.advance(len(chunk))
    return h.hexdigest()


def combine(entries: dict[str, str]) -> str:
    """One digest for a set of (relative path -> digest) entries, independent of their order."""
    h = _fast_hash()
    for rel in sorted(entries):
        h.update(rel.encode() + b"\0" + entries[rel].encode() + b"\n")
    return h.hexdigest()


def json_digest(value: Any) -> str:
    """A stable digest of a JSON-able value (keys sorted); used for cache keys."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


def walk_files(root: Path, skip: Callable[[str], bool] = lambda rel: False) -> list[tuple[str, Path]]:
    """All regular files below `root` as (posix relative path, path), sorted."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for fn in sorted(filenames):
            p = Path(dirpath) / fn
            rel = p.relative_to(root).as_posix()
            if not skip(rel):
                out.append((rel, p))
    return out


class DigestCache:
    """Remembers digests by file stat, in SQLite at `db` once its folder exists (until then,
and with `db` None, in memory for this process only)."""

    def __init__(self, db: Path | None):
        self._db_path = db
        self._conn: sqlite3.Connection | None = None
        self._memory: dict[tuple, str] = {}
        self._dirty = False

    def _connect(self) -> sqlite3.Connection | None:
        if self._conn is None and self._db_path is not None and self._db_path.parent.is_dir():
            try:
                self._conn = sqlite3.connect(self._db_path, timeout=10)
                self._conn.execute(
                    "CREATE TABLE IF NOT EXISTS digests (path TEXT, flavor TEXT, size INTEGER, "
                    "mtime_ns INTEGER, inode INTEGER, digest TEXT, PRIMARY KEY (path, flavor))")
            except sqlite3.Error:
                self._db_path = None  # a broken or read-only cache only costs speed
                self._conn = None
        return self._conn

    def cached(self, path: Path, flavor: str, compute: Callable[[Path], str]) -> str:
        """`compute(path)`, or the digest remembered for this exact file state."""
        st = path.stat()
        stamp = (st.st_size, st.st_mtime_ns, st.st_ino)
        mkey = (str(path), flavor) + stamp
        if mkey in self._memory:
            return self._memory[mkey]
        conn = self._connect()
        if conn is not None:
            try:
                row = conn.execute("SELECT size, mtime_ns, inode, digest FROM digests WHERE path=? AND flavor=?",
                                   (str(path), flavor)).fetchone()
            except sqlite3.Error:
                row = None
            if row and tuple(row[:3]) == stamp:
                self._memory[mkey] = row[3]
                return row[3]
        digest = compute(path)
        self._memory[mkey] = digest
        if conn is not None:
            try:
                conn.execute("INSERT OR REPLACE INTO digests VALUES (?,?,?,?,?,?)",
                             (str(path), flavor, *stamp, digest))
                self._dirty = True
            except sqlite3.Error:
                pass
        return digest

    def file(self, path: Path, progress: HashProgress | None = None) -> str:
        return self.cached(path, "raw", lambda p: file_digest(p, progress))

    def path(self, path: Path) -> str:
        """Digest of a file, or of every file below a folder (names included); a large one's
        hashing reports its progress."""
        files = walk_files(path) if path.is_dir() else [(path.name, path)]
        progress = HashProgress(str(path), lambda: sum(p.stat().st_size for _, p in files))
        digests = {rel: self.file(p, progress) for rel, p in files}
        return "dir:" + combine(digests) if path.is_dir() else digests[path.name]

    def close(self) -> None:
        if self._conn is not None:
            try:
                if self._dirty:
                    self._conn.commit()
                self._conn.close()
            except sqlite3.Error:
                pass
            self._conn = None
