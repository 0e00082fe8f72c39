"""The one error type for a user's mistakes, shared by every layer.

A recipe turns :class:`UserError` (and :class:`~mvp_tr.core.checkpoint.CheckpointError`, whose
message names the user's file and the fix) into one ``error: ...`` line and exit code 2; every
other exception is a bug and keeps its traceback (``recipes/cli.py``). Raise it where user input
enters: a recipe's config, a name looked up in a registry, a file the user must place. Its message
names what was wrong and how to fix it, in one line.

It subclasses ``ValueError`` so that code (and tests) catching ``ValueError`` for bad input keeps
working.

Example:
    >>> from mvp_tr.core.errors import UserError
    >>> try:
    ...     raise UserError("demos must be a positive integer, got 0: pass e.g. demos=20")
    ... except ValueError as e:
    ...     print(e)
    demos must be a positive integer, got 0: pass e.g. demos=20
"""

from __future__ import annotations

import errno
import math
import os

__all__ = ["UserError", "NoSpace"]


class UserError(ValueError):
    """A mistake in what the user asked for; the message says what was wrong and how to fix it."""


class NoSpace(UserError, OSError):
    """The file system holding ``path`` is full: ``no space left on <path> (about N MB needed)``.

    Raised by :mod:`mvp_tr.core.space` for a free-space check that fails and for ``ENOSPC`` /
    ``EDQUOT`` at any write. It is also an ``OSError`` with ``errno`` ENOSPC, so code that skips a
    failed optional write (``except OSError``) keeps doing so. ``nbytes`` is the size of the write
    (MB = 10^6 bytes, rounded up).

    Example:
        >>> print(NoSpace("/data/demos", 15_000_001))
        no space left on /data/demos (about 16 MB needed)
    """

    def __init__(self, path: str | os.PathLike, nbytes: int):
        self.path, self.nbytes = os.fspath(path), int(nbytes)
        super().__init__(f"no space left on {self.path} (about {max(1, math.ceil(self.nbytes / 1e6))} MB needed)")
        self.errno = errno.ENOSPC

    def __reduce__(self):
        return type(self), (self.path, self.nbytes)
