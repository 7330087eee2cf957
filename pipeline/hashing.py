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
from pathlib import Path
from typing import Any, Callable

try:
    import xxhash

    _fast_hash = xxhash.xxh3_128
except ImportError:  # a bare GPU machine may lack xxhash; blake2b is slower but always there
    def _fast_hash():
        return hashlib.blake2b(digest_size=16)

CHUNK = 8 << 20


def file_digest(path: Path) -> str:
    """xxh3-128 (blake2b-128 without xxhash) of a file's bytes, streamed."""
    h = _fast_hash()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            h.update(chunk)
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

    def file(self, path: Path) -> str:
        return self.cached(path, "raw", file_digest)

    def path(self, path: Path) -> str:
        """Digest of a file, or of every file below a folder (names included)."""
        if path.is_dir():
            return "dir:" + combine({rel: self.file(p) for rel, p in walk_files(path)})
        return self.file(path)

    def close(self) -> None:
        if self._conn is not None:
            try:
                if self._dirty:
                    self._conn.commit()
                self._conn.close()
            except sqlite3.Error:
                pass
            self._conn = None
