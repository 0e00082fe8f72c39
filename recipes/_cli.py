"""Shared recipe plumbing: user mistakes end in one line, not a traceback."""

from __future__ import annotations

import contextlib
import os
import sys

from mvp_tr.checkpoint import CheckpointError

USER_ERRORS = (ValueError, KeyError, FileNotFoundError, CheckpointError)


@contextlib.contextmanager
def user_errors():
    """Turn the errors a user can cause into ``error: <message>`` and exit code 2.

    Set ``MVP_TR_DEBUG=1`` to see the full traceback instead.
    """
    try:
        yield
    except USER_ERRORS as e:
        if os.environ.get("MVP_TR_DEBUG"):
            raise
        msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        print(f"error: {msg}", file=sys.stderr)
        sys.exit(2)
