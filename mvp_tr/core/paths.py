"""Where the project keeps what it makes and fetches: one cache root, ``$MVP_TR_HOME``.

Layout under the root: ``demos/`` (episode datasets), ``features/`` (frozen-encoder feature
cache), ``weights/`` (published checkpoints, downloaded or placed by hand), ``pretrained/`` (the
sim MAE), ``frames/`` and ``sim_frames/`` (pre-training images).

Example:
    >>> import os, tempfile
    >>> os.environ["MVP_TR_HOME"] = tempfile.mkdtemp()
    >>> cache_dir("weights").name
    'weights'
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["HOME_ENV", "cache_root", "cache_dir"]

HOME_ENV = "MVP_TR_HOME"


def cache_root() -> Path:
    """``$MVP_TR_HOME``, else ``$XDG_CACHE_HOME/mvp_tr`` (``~/.cache/mvp_tr``); not created."""
    root = os.environ.get(HOME_ENV)
    if root is None:
        root = os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "mvp_tr")
    return Path(root).expanduser()


def cache_dir(*parts: str) -> Path:
    """A folder under :func:`cache_root` (created if missing)."""
    p = cache_root().joinpath(*parts)
    p.mkdir(parents=True, exist_ok=True)
    return p
