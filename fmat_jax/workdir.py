"""``<workdir>/train.lock``: one process trains in a workdir at a time (:class:`WorkdirLock`).

A second process is refused with :class:`WorkdirLockedError` naming the holder; a lock left by a
killed process is taken over. See ``docs/RELIABILITY.md``.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import socket
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["LOCK_NAME", "WorkdirLock", "WorkdirLockedError"]

log = logging.getLogger("fmat_jax.train")  # the lock's warnings are training's: one logger for both


class WorkdirLockedError(RuntimeError):
    """Another live process holds the workdir's ``train.lock``."""


LOCK_NAME = "train.lock"


class WorkdirLock:
    """``<workdir>/train.lock``: held by the one process that trains in a workdir.

    The file holds the holder's pid, host and start time (JSON) and is locked with
    ``fcntl.flock``, which the kernel releases when the holder exits in any way (``kill -9``
    included): a lock file whose lock is free is stale and is taken over (with a warning naming
    the dead holder). On a filesystem without ``flock`` the holder's pid is checked instead
    (same host only; a lock of another host must then be removed by hand). Released (the file
    removed) by :meth:`release` or on leaving a ``with`` block.
    """

    def __init__(self, workdir: str | os.PathLike[str]) -> None:
        self.path = Path(workdir) / LOCK_NAME
        self._fd: int | None = None

    def _holder(self, fd: int | None = None) -> dict[str, Any]:
        try:
            if fd is not None:
                os.lseek(fd, 0, os.SEEK_SET)
                text = os.read(fd, 4096).decode("utf-8", "replace")
            else:
                text = self.path.read_text(encoding="utf-8", errors="replace")
            holder = json.loads(text)
            return holder if isinstance(holder, dict) else {}
        except (OSError, ValueError):
            return {}

    def _refuse(self, holder: Mapping[str, Any]) -> WorkdirLockedError:
        who = f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}, since {holder.get('started', '?')}"
        return WorkdirLockedError(
            f"{self.path.parent}: another process is training in this workdir ({who}; lock file {self.path}). "
            "Two writers would interleave checkpoints and metrics.jsonl: wait for it to finish, stop it, or use "
            "another --workdir."
        )

    def _write_self(self, fd: int) -> None:
        me = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "argv": sys.argv[:8]}
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(me) + "\n").encode())
        os.fsync(fd)

    def _warn_stale(self, holder: Mapping[str, Any]) -> None:
        if holder:
            log.warning("%s: taking over a stale lock of pid %s on %s (started %s; that process is gone)",
                        self.path, holder.get("pid"), holder.get("host"), holder.get("started"))

    def acquire(self) -> WorkdirLock:
        """Take the lock; ``WorkdirLockedError`` naming the holder when a live process has it."""
        if self._fd is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(100):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._holder(fd)
                os.close(fd)
                raise self._refuse(holder) from None
            except OSError as err:
                os.close(fd)
                if err.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                    return self._acquire_by_pid()
                raise
            try:  # the file we locked must still be the one at the path (a holder may have just released it)
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            self._warn_stale(self._holder(fd))
            self._write_self(fd)
            self._fd = fd
            return self
        raise WorkdirLockedError(f"{self.path}: could not take the lock (it kept being replaced)")

    def _acquire_by_pid(self) -> WorkdirLock:
        """Fallback without ``flock``: ``O_EXCL`` creation, a dead holder's file removed first."""
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                holder = self._holder()
                pid = holder.get("pid")
                alive = True
                if holder.get("host") == socket.gethostname() and isinstance(pid, int):
                    try:
                        os.kill(pid, 0)
                    except ProcessLookupError:
                        alive = False
                    except PermissionError:
                        alive = True
                if alive:
                    raise self._refuse(holder) from None
                self._warn_stale(holder)
                self.path.unlink(missing_ok=True)
                continue
            self._write_self(fd)
            self._fd = fd
            return self
        raise self._refuse(self._holder())

    def release(self) -> None:
        """Remove the lock file and release the lock (no-op when not held)."""
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)  # while still locked: nobody takes over a file being removed
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> WorkdirLock:
        return self.acquire()

    def __exit__(self, *exc_info: object) -> None:
        self.release()
