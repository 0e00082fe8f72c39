"""Free space: checked before a write and reserved for it, so a full disk is one error, never a signal.

Every write of ours goes through here (episodes, the feature cache, checkpoints and
:func:`~mvp_tr.core.checkpoint.atomic_write_bytes`): :func:`require_space` compares the size with
the free space, :func:`write_reserved` allocates a file's bytes (``posix_fallocate``) before
writing them with plain ``write()`` — a write through an unallocated memory map on a full file
system is ``SIGBUS`` and kills the process without a word — and :func:`no_space` turns ``ENOSPC``
or ``EDQUOT`` from any of it into :class:`~mvp_tr.core.errors.NoSpace`:
``no space left on <path> (about N MB needed)``.

Example:
    >>> import os, tempfile
    >>> folder = tempfile.mkdtemp()
    >>> data = b"x" * 1000
    >>> with no_space(folder, len(data)):
    ...     require_space(folder, len(data))
    ...     fd = os.open(os.path.join(folder, "f"), os.O_WRONLY | os.O_CREAT)
    ...     try:
    ...         write_reserved(fd, data)
    ...     finally:
    ...         os.close(fd)
    >>> os.path.getsize(os.path.join(folder, "f"))
    1000
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
from pathlib import Path

from mvp_tr.core.errors import NoSpace

__all__ = ["no_space", "require_space", "write_reserved"]

FULL = (errno.ENOSPC, errno.EDQUOT)
_NO_FALLOCATE = (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS)   # write() still reports a full disk there


def require_space(path: str | os.PathLike, nbytes: int) -> None:
    """Raise :class:`NoSpace` unless the file system of ``path`` (or of its nearest existing parent)
    has ``nbytes`` free."""
    where = Path(path).absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    if shutil.disk_usage(where).free < nbytes:
        raise NoSpace(path, nbytes)


@contextlib.contextmanager
def no_space(path: str | os.PathLike, nbytes: int):
    """Re-raise ``ENOSPC`` / ``EDQUOT`` inside the block as :class:`NoSpace` naming ``path`` and ``nbytes``
    (a :class:`NoSpace` of a nested write too: the outer block names the whole write)."""
    try:
        yield
    except OSError as e:
        if e.errno in FULL:
            raise NoSpace(path, nbytes) from e
        raise


def write_reserved(fd: int, data, *, fsync: bool = False) -> None:
    """Allocate ``len(data)`` bytes of the empty file ``fd``, then write ``data`` (bytes-like) in full.

    The allocation makes a full disk an ``OSError`` (ENOSPC) before any byte is written; a file
    system without ``posix_fallocate`` is written all the same (``write()`` reports ENOSPC there).
    """
    view = memoryview(data).cast("B")
    if len(view):
        try:
            os.posix_fallocate(fd, 0, len(view))
        except OSError as e:
            if e.errno not in _NO_FALLOCATE:
                raise
    while len(view):
        view = view[os.write(fd, view):]
    if fsync:
        os.fsync(fd)
