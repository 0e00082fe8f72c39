"""Shared recipe plumbing: process settings applied once at the entry point, user mistakes in one line."""

from __future__ import annotations

import contextlib
import os
import sys

from mvp_tr.core.checkpoint import CheckpointError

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


def setup_process(recipe: str) -> dict:
    """Apply the process settings (:func:`mvp_tr.core.runtime.apply_process_settings`) and print
    them once, as the first line of the run's log. Every recipe's ``main`` calls it first."""
    from mvp_tr.core.runtime import apply_process_settings

    settings = apply_process_settings()
    print(f"[{recipe}] process: " + ", ".join(f"{k}={v}" for k, v in settings.items()), flush=True)
    return settings
