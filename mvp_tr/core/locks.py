"""Inter-process file locks that wait for the other process and say so.

Two jobs on one machine often want the same thing at once: the demos of one task and seed (a
sweep's jobs), the features of one encoder on one episode, the sim MAE. The first takes an
exclusive ``flock`` and does the work; the second prints one line naming the holder and waits, then
finds the work done and reuses it. The OS releases a lock when its process dies, even on SIGKILL,
so a crashed holder never blocks anyone; its partial state is the next holder's to resume.

Example:
    >>> import os, tempfile
    >>> path = os.path.join(tempfile.mkdtemp(), ".lock")
    >>> with exclusive(path, what="building something"):
    ...     busy = try_acquire(path)      # another open of the file: the lock is held
    >>> busy is None, try_acquire(path) is not None
    (True, True)
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import sys
import time
from pathlib import Path

__all__ = ["acquire", "try_acquire", "release", "exclusive", "holder"]


def _open(path) -> int:
    return os.open(path, os.O_RDWR | os.O_CREAT, 0o644)


def _own(fd: int) -> int:
    """Record this process as the holder (the lock file's only content: the pid)."""
    os.ftruncate(fd, 0)
    os.pwrite(fd, str(os.getpid()).encode(), 0)
    return fd


def holder(path: str | os.PathLike) -> int | None:
    """The pid recorded by the process that last held ``path`` (None when unknown)."""
    try:
        return int(Path(path).read_text().strip() or 0) or None
    except (OSError, ValueError):
        return None


def try_acquire(path: str | os.PathLike) -> int | None:
    """Take the lock if it is free: its file descriptor, or None when another holder has it."""
    fd = _open(path)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        os.close(fd)
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            return None
        raise
    return _own(fd)


def acquire(path: str | os.PathLike, *, what: str, echo=None) -> int:
    """Take the lock, waiting for its holder if there is one; returns the file descriptor.

    Args:
        path: the lock file (created if missing).
        what: what the holder is doing, for the waiting line ("collecting demos into <folder>").
        echo: where the waiting line goes (default: stderr).
    """
    fd = try_acquire(path)
    if fd is not None:
        return fd
    pid = holder(path)
    say = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    say(f"[wait] another process{f' (pid {pid})' if pid else ''} is {what}; waiting for it to finish, "
        "then reusing what it made (Ctrl-C to stop)")
    t0 = time.monotonic()
    fd = _open(path)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
    except BaseException:
        os.close(fd)
        raise
    say(f"[wait] done after {time.monotonic() - t0:.0f} s")
    return _own(fd)


def release(fd: int | None) -> None:
    """Release a lock taken by :func:`acquire` or :func:`try_acquire` (None: nothing to do)."""
    if fd is not None:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


@contextlib.contextmanager
def exclusive(path: str | os.PathLike, *, what: str, echo=None):
    """Hold the lock for the ``with`` block, waiting and saying so if another process has it."""
    fd = acquire(path, what=what, echo=echo)
    try:
        yield fd
    finally:
        release(fd)
