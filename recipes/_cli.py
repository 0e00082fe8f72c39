"""Shared recipe plumbing: process settings applied once at the entry point, user mistakes in one line."""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
from pathlib import Path

from mvp_tr.core.checkpoint import CheckpointError
from mvp_tr.core.errors import UserError

# Only errors that are the user's to fix. A CheckpointError always names a file the user gave or must
# place (a local weights path, a published download, a corrupt cache entry) and how to fix it. Any
# other exception, a ValueError or KeyError of our own included, is a bug: it keeps its traceback.
USER_ERRORS = (UserError, CheckpointError)


@contextlib.contextmanager
def user_errors():
    """Turn :class:`~mvp_tr.core.errors.UserError` and ``CheckpointError`` into ``error: <message>``
    and exit code 2; every other exception propagates with its traceback. A mistake leaves nothing
    behind: the run dir Hydra made for this run is removed when it holds only Hydra's own files.

    Set ``MVP_TR_DEBUG=1`` to see the full traceback of a user error too.
    """
    try:
        yield
    except USER_ERRORS as e:
        if os.environ.get("MVP_TR_DEBUG"):
            raise
        print(f"error: {e}", file=sys.stderr)
        discard_hydra_only_run_dir()
        sys.exit(2)


def discard_hydra_only_run_dir() -> None:
    """Remove this Hydra run's output dir if all it holds is ``.hydra/`` and the job's ``.log``: what
    Hydra writes before the recipe starts. A dir with anything else in it (a resumed run) is kept."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return
    out = Path(HydraConfig.get().runtime.output_dir)
    entries = list(out.iterdir()) if out.is_dir() else []
    if entries and all(p.name == ".hydra" or (p.is_file() and p.suffix == ".log") for p in entries):
        shutil.rmtree(out, ignore_errors=True)


def setup_process(recipe: str) -> dict:
    """Apply the process settings (:func:`mvp_tr.core.runtime.apply_process_settings`) and print
    them once, as the first line of the run's log. Every recipe's ``main`` calls it first."""
    from mvp_tr.core.runtime import apply_process_settings

    settings = apply_process_settings()
    print(f"[{recipe}] process: " + ", ".join(f"{k}={v}" for k, v in settings.items()), flush=True)
    return settings
