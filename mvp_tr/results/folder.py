"""A run folder holds one config: which config a folder's outputs come from, refusing another's, replacing them.

Every compare run (:func:`mvp_tr.study.compare.run_compare`, each cell of a study, the offline
:func:`mvp_tr.study.offline.run_offline`) claims its folder with :func:`claim` once its inputs are checked,
before any work, and writes ``run.json`` (its ``config_hash`` and the arguments hashed) there first.
A folder holding ``results.json`` or ``policies/`` of another config (``run.json``'s hash, else
``results.json``'s; neither: an unrecorded one) is refused with one :class:`UserError`, unless
``overwrite``: then the run is built in ``<folder>/.overwrite/`` and :func:`swap_in` replaces the
folder's outputs whole when it is done, so nothing of the other config (a policy of an encoder it no
longer has) survives; what Hydra wrote for this run (``.hydra/``, the job's ``.log``) stays. A folder
of this same config is resumed (:func:`finished`) or recomputed in place, as before.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path

from mvp_tr.core.checkpoint import atomic_write_text
from mvp_tr.core.errors import UserError
from mvp_tr.results.document import hashed_arguments, read_results, run_hash

__all__ = ["MARKER", "recorded_hash", "finished", "conflict", "claim", "swap_in"]

MARKER = "run.json"
_ASIDE, _REPLACED = ".overwrite", ".replaced"  # a replacement being built; the outputs it replaces, being removed


def _hydra_own(p: Path) -> bool:
    """What Hydra writes into a run's folder before the recipe starts: ``.hydra/`` and the job's ``.log``."""
    return p.name == ".hydra" or (p.is_file() and p.suffix == ".log")


def _hash_in(path: Path) -> str | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc.get("config_hash") if isinstance(doc, dict) else None


def recorded_hash(run_dir: str | Path) -> str | None:
    """The ``config_hash`` of the run that last started in ``run_dir`` (``run.json``), else of its
    ``results.json`` (a run from before ``run.json``); None when neither records one."""
    return _hash_in(Path(run_dir) / MARKER) or _hash_in(Path(run_dir) / "results.json")


def finished(run_dir: str | Path, config_hash: str) -> dict | None:
    """``run_dir``'s results when its ``results.json`` is of ``config_hash`` (checked:
    :func:`mvp_tr.results.document.read_results`, a UserError if it was damaged), else None."""
    path = Path(run_dir) / "results.json"
    return read_results(path) if _hash_in(path) == config_hash else None


def conflict(run_dir: str | Path, config_hash: str) -> str | None:
    """Why ``run_dir`` cannot take a run of ``config_hash``: it holds ``results.json`` or
    ``policies/`` of another (or an unrecorded) config. None when it can."""
    run_dir = Path(run_dir)
    if not ((run_dir / "results.json").exists() or (run_dir / "policies").exists()):
        return None
    held = recorded_hash(run_dir)
    if held == config_hash:
        return None
    outputs = sorted(p.name for p in run_dir.iterdir() if not _hydra_own(p) and p.name not in (_ASIDE, _REPLACED))
    whose = f"config_hash {held}" if held else "an unrecorded config: no run.json, no config_hash in results.json"
    return f"{run_dir} holds the outputs of another config ({', '.join(outputs)}; {whose}; this run's: {config_hash})"


def claim(run_dir: str | Path, arguments: Mapping, *, overwrite: bool = False) -> Path:
    """Take ``run_dir`` for a run of these arguments (hashed as :func:`mvp_tr.results.document.run_hash`) and
    write its ``run.json``; returns the folder to write the outputs into: ``run_dir``, or with
    ``overwrite`` and another config's outputs there, the folder they are built in until
    :func:`swap_in` (which the run calls when it is done).

    Raises:
        UserError: ``run_dir`` holds another config's outputs and ``overwrite`` is off.
    """
    run_dir, config_hash = Path(run_dir), run_hash(arguments)
    problem = conflict(run_dir, config_hash)
    if problem and not overwrite:
        raise UserError(f"{problem}. A run folder holds one config: give another run dir (hydra.run.dir=...), "
                        "or pass overwrite=true to replace its outputs whole")
    for leftover in (_ASIDE, _REPLACED):  # of a replacement that was interrupted
        shutil.rmtree(run_dir / leftover, ignore_errors=True)
    out = run_dir / _ASIDE if problem else run_dir
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(json.dumps({"config_hash": config_hash, "arguments": hashed_arguments(arguments)}, indent=1),
                      out / MARKER)
    return out


def swap_in(out: str | Path, run_dir: str | Path) -> None:
    """Replace ``run_dir``'s outputs with those built in ``out`` (:func:`claim`); nothing when ``out``
    is ``run_dir``. Every earlier output goes; ``.hydra/`` and the ``.log`` of this run stay."""
    out, run_dir = Path(out), Path(run_dir)
    if out == run_dir:
        return
    trash = run_dir / _REPLACED
    trash.mkdir()
    for p in list(run_dir.iterdir()):
        if p not in (out, trash) and not _hydra_own(p):
            p.rename(trash / p.name)
    for p in list(out.iterdir()):
        p.rename(run_dir / p.name)
    out.rmdir()
    shutil.rmtree(trash)
