"""One lock per outputs folder, so two `pipeline run`s never write the same cache at once.

The lock is an `fcntl.flock` on outputs/.lock, which the kernel releases when the holder dies
(even by SIGKILL), so a lock can never stay stuck. The file also names its holder (pid, host,
command, start time) so a waiting run can say whom it waits for, and a run that takes over
from a dead holder says so.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Callable

from pipeline.engine.errors import LockTimeout, UserError


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def describe_holder(info: dict) -> str:
    since = time.strftime("%H:%M:%S", time.localtime(info.get("started", 0)))
    return f"pid {info.get('pid')} on {info.get('host')} ({info.get('command')!s}, since {since})"


class OutputsLock:
    def __init__(self, outputs: Path, say: Callable[[str], None] = lambda msg: print(msg, file=sys.stderr)):
        self.path = outputs / ".lock"
        self.say = say
        self._fd: int | None = None

    def _holder(self) -> dict:
        try:
            with open(self.path) as f:
                return json.loads(f.read() or "{}")
        except (OSError, json.JSONDecodeError):
            return {}

    def acquire(self, timeout: float) -> None:
        """Take the lock, waiting up to `timeout` seconds for another run to finish."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as e:
            raise UserError(f"cannot take the lock {self.path}: {e.strerror} (it must be a plain file; "
                            f"remove it if no run is going)") from None
        deadline = time.monotonic() + timeout
        told = False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                holder = self._holder()
                if time.monotonic() >= deadline:
                    os.close(fd)
                    raise LockTimeout(f"{self.path.parent} is locked by {describe_holder(holder)}; "
                                      f"gave up after {timeout:g} s (see --lock-timeout)")
                if not told:
                    self.say(f"waiting for {self.path.parent}: locked by {describe_holder(holder)}")
                    told = True
                time.sleep(0.1)
        previous = self._holder()
        pid = previous.get("pid")
        if pid and pid != os.getpid() and previous.get("host") == socket.gethostname() and not _alive(pid):
            self.say(f"note: the previous run ({describe_holder(previous)}) ended without releasing "
                     f"the lock; taking over (unfinished stages will run again)")
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "command": " ".join(["pipeline", *sys.argv[1:]]), "started": time.time()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "OutputsLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
