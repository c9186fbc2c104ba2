"""The writer lock of a campaign store: one ``aoc dataset`` (or :func:`generate`) at a time.

Two runs on one store would each see the same chunks missing and each compute all of them.
The lock is the file ``<store>.lock`` beside the store (a sibling, so it exists before the store
is created), holding the holder's pid, host, start time and command line as JSON. Mutual
exclusion comes from ``fcntl.flock`` on that file, which the kernel drops when the holder dies
however it dies (SIGKILL, OOM, a crash): a lock file left behind by a dead writer is therefore
taken over (with a warning naming the dead pid) rather than blocking the store forever. After
taking the ``flock`` the holder checks that the path still names the file it locked (a releaser
unlinks it), so two writers can never each hold a different file. Where ``flock`` is not
available, the file is created exclusively and a lock whose pid is not running on this host is
taken over.

A second writer does not wait: it stops at once with :class:`StoreLockedError`, naming the lock
file and the pid holding it (``aoc`` prints it on one line and exits 2).
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any, Iterator

from aocompanion.data.store import StoreError

log = logging.getLogger(__name__)

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None


class StoreLockedError(StoreError):
    """Another live process is writing the store."""


def lock_path(store: str | os.PathLike) -> Path:
    store = Path(store)
    return store.with_name(store.name + ".lock")


def _holder_info() -> dict[str, Any]:
    return {"pid": os.getpid(), "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": " ".join(sys.argv)}


def read_holder(lock: str | os.PathLike) -> dict[str, Any]:
    """The JSON the holder wrote ({} when absent or unreadable)."""
    try:
        info = json.loads(Path(lock).read_text() or "{}")
        return info if isinstance(info, dict) else {}
    except (OSError, ValueError):
        return {}


def pid_alive(pid: Any) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


WHY = "two writers would compute the same chunks"


def _locked_message(store: Path, lock: Path, holder: dict[str, Any], why: str = WHY) -> str:
    who = f"pid {holder.get('pid', '?')}"
    if holder.get("host") and holder.get("host") != socket.gethostname():
        who += f" on {holder['host']}"
    since = f", since {holder['started']}" if holder.get("started") else ""
    return (f"{store} is being written by another process ({who}{since}; lock {lock}): {why}. Wait for it "
            f"to finish (or stop it) and run again; a lock left by a process that no longer runs is taken over")


def _write(fd: int, info: dict[str, Any]) -> None:
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, (json.dumps(info) + "\n").encode())
    os.fsync(fd)


def _take_over_warning(lock: Path, previous: dict[str, Any]) -> None:
    if previous.get("pid") not in (None, os.getpid()):
        log.warning("took over the stale lock %s of pid %s (no longer running)", lock, previous.get("pid"))


def _acquire_flock(store: Path, lock: Path, why: str = WHY) -> int | None:
    """The fd of the flocked lock file; None when flock is not supported here."""
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StoreLockedError(_locked_message(store, lock, read_holder(lock), why)) from None
        except OSError:  # e.g. a file system without locks
            os.close(fd)
            return None
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)  # the previous holder unlinked it after we opened it: lock the new one


def _acquire_exclusive(store: Path, lock: Path, why: str = WHY) -> int:
    for _ in range(100):
        try:
            return os.open(lock, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            holder = read_holder(lock)
            here = holder.get("host") in (None, socket.gethostname())
            if not here or pid_alive(holder.get("pid")):
                raise StoreLockedError(_locked_message(store, lock, holder, why)) from None
            _take_over_warning(lock, holder)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(lock)
    raise StoreLockedError(_locked_message(store, lock, read_holder(lock), why))


@contextlib.contextmanager
def writer_lock(store: str | os.PathLike, why: str = WHY) -> Iterator[Path]:
    """Hold the writer lock of ``store`` for the block; StoreLockedError if a live process has it.
    ``why``: what two writers would do, for the message (a store's: compute the same chunks)."""
    store = Path(store)
    lock = lock_path(store)
    if lock.parent.exists() and not lock.parent.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "not a directory", str(lock.parent))
    lock.parent.mkdir(parents=True, exist_ok=True)
    fd = _acquire_flock(store, lock, why) if fcntl is not None else None
    if fd is None:
        fd = _acquire_exclusive(store, lock, why)
    else:
        _take_over_warning(lock, read_holder(lock))
    try:
        _write(fd, _holder_info())
        yield lock
    finally:
        # Unlink while still holding it (see the module docstring), then release.
        with contextlib.suppress(OSError):
            os.unlink(lock)
        os.close(fd)
