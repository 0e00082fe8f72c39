"""The one error type for a user's mistakes, shared by every layer.

A recipe turns :class:`UserError` (and :class:`~mvp_tr.core.checkpoint.CheckpointError`, whose
message names the user's file and the fix) into one ``error: ...`` line and exit code 2; every
other exception is a bug and keeps its traceback (``recipes/_cli.py``). Raise it where user input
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

__all__ = ["UserError"]


class UserError(ValueError):
    """A mistake in what the user asked for; the message says what was wrong and how to fix it."""
