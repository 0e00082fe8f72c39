"""Training checkpoints of MAE pre-training: atomic, rotated, validated, with per-rank RNG states.

* ``checkpoint-<step:08d>.pth`` is written through :func:`mvp_tr.core.checkpoint.atomic_save` (temp
  file + fsync + rename), so a process killed mid-write leaves only a hidden ``.tmp`` file that
  never matches the pattern, and the previous checkpoint stays the latest.
* Older checkpoints are pruned only *after* a successful save; at least two are kept.
* ``resume=auto`` walks the checkpoints newest first, names and skips any that fail to load or
  lack the training state, and never silently restarts when checkpoints exist but none is
  valid. A checkpoint holding a non-finite weight is never written.
* :func:`check_resume_config` lists changed settings (batch size, world size, accumulation …)
  and refuses a changed architecture.
"""

from __future__ import annotations

import random
import re
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from mvp_tr.core.checkpoint import CheckpointError, atomic_save, safe_load
from mvp_tr.core.errors import UserError

__all__ = ["CheckpointManager", "ResumeConfigWarning", "check_resume_config", "rng_state", "set_rng_states",
           "gather_rng_states"]

_PATTERN = re.compile(r"^checkpoint-(\d{8})\.pth$")
_REQUIRED = ("model", "optimizer", "scaler", "step", "epoch", "samples_in_epoch", "rng", "config")
# settings whose change makes a resumed run a different run: warn and list them
_WATCHED = ("batch_size", "accum_iter", "world_size", "effective_batch", "epochs", "blr", "lr", "min_lr",
            "warmup_epochs", "weight_decay", "seed", "dataset_size", "amp")


class ResumeConfigWarning(UserWarning):
    """Resuming with settings that differ from the checkpoint's."""


class CheckpointManager:
    """Save / find / load the training checkpoints of one run folder.

    Args:
        directory: ``<run dir>/checkpoints``.
        keep: checkpoints retained (newest first), at least 2.

    Example:
        >>> import tempfile
        >>> m = CheckpointManager(tempfile.mkdtemp(), keep=2)
        >>> m.latest() is None
        True
    """

    def __init__(self, directory: str | Path, keep: int = 3):
        self.dir = Path(directory)
        self.keep = max(2, int(keep))

    def list(self) -> list[Path]:
        """Committed checkpoints, oldest first (temp files of interrupted writes never match)."""
        if not self.dir.is_dir():
            return []
        found = [(int(m.group(1)), p) for p in self.dir.iterdir() if (m := _PATTERN.match(p.name))]
        return [p for _, p in sorted(found)]

    def latest(self) -> Path | None:
        files = self.list()
        return files[-1] if files else None

    def save(self, state: dict, step: int) -> Path:
        """Write ``state`` as ``checkpoint-<step>.pth`` atomically, then prune beyond ``keep``."""
        for name, t in state["model"].items():
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                raise CheckpointError(f"refusing to write checkpoint at step {step}: model tensor {name} "
                                      "holds NaN/inf")
        path = atomic_save(state, self.dir / f"checkpoint-{step:08d}.pth")
        for old in self.list()[:-self.keep]:
            old.unlink(missing_ok=True)
        return path

    @staticmethod
    def load(path: str | Path) -> dict:
        """Load and validate one checkpoint; :class:`CheckpointError` names the file otherwise."""
        path = Path(path)
        state = safe_load(path)
        if not isinstance(state, dict) or any(k not in state for k in _REQUIRED):
            have = sorted(state)[:8] if isinstance(state, dict) else type(state).__name__
            raise CheckpointError(f"checkpoint {path} is not an MAE training checkpoint (needs {list(_REQUIRED)}, "
                                  f"has {have}); pass resume=none or another file")
        return state

    def resolve(self, resume: str | None, warn: Callable[[str], None] = print) -> tuple[Path, dict] | None:
        """What ``resume`` asks for: ``(path, state)`` or None for a fresh start.

        ``auto``: the newest checkpoint that loads; unreadable ones are named and skipped; if
        there are checkpoints and none loads, :class:`CheckpointError` (never a silent restart).
        ``none``: fresh start. A path: that file, or :class:`CheckpointError` naming it.
        """
        if resume in (None, "", "none", "never", "false", False):
            if self.list():
                warn(f"resume=none: starting fresh although {self.dir} holds checkpoints; they will be rotated out")
            return None
        if resume != "auto":
            return Path(resume), self.load(resume)
        files = self.list()
        bad = []
        for p in reversed(files):
            try:
                return p, self.load(p)
            except CheckpointError as e:
                bad.append(p.name)
                warn(f"skipping unusable checkpoint: {e}")
                warnings.warn(str(e), ResumeConfigWarning, stacklevel=2)
        if bad:
            raise CheckpointError(f"no valid checkpoint in {self.dir} (unusable: {', '.join(bad)}); delete them "
                                  "or pass resume=none to start over")
        return None


def check_resume_config(saved: dict, current: dict, path: Path, warn: Callable[[str], None] = print) -> list[str]:
    """Compare a checkpoint's run settings with the current ones.

    A changed model architecture raises ``ValueError``; changed training settings produce one
    :class:`ResumeConfigWarning` listing ``name: old -> new`` and are returned.

    Example:
        >>> check_resume_config({"batch_size": 4, "model": {}}, {"batch_size": 8, "model": {}}, Path("c.pth"),
        ...                     warn=lambda s: None)  # doctest: +SKIP
        ['batch_size: 4 -> 8']
    """
    if saved.get("model") != current.get("model"):
        diff = [f"{k}: {saved['model'].get(k)} -> {v}" for k, v in current.get("model", {}).items()
                if saved.get("model", {}).get(k) != v]
        raise UserError(f"checkpoint {path} was trained with another model ({', '.join(diff)}); resume with the "
                         "same model settings or pass resume=none / another hydra.run.dir")
    changed = [f"{k}: {saved.get(k)} -> {current.get(k)}" for k in _WATCHED if saved.get(k) != current.get(k)]
    if changed:
        msg = (f"resuming {path} with changed settings: {'; '.join(changed)} (the data position is kept in "
               "samples; the schedule continues in epochs)")
        warn(msg)
        warnings.warn(msg, ResumeConfigWarning, stacklevel=2)
    return changed


def rng_state() -> dict:
    """Python, numpy, torch CPU (and CUDA) RNG states as weights_only-loadable objects."""
    np_state = np.random.get_state()
    state = {"python": random.getstate(), "torch": torch.get_rng_state(),
             "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                       "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_states(states: list[dict], rank: int) -> None:
    """Restore this rank's RNG states from a checkpoint's per-rank list."""
    if rank >= len(states):
        warnings.warn(f"checkpoint has RNG states for {len(states)} ranks, this is rank {rank}: reseeding it",
                      ResumeConfigWarning, stacklevel=2)
        torch.manual_seed(int(torch.randint(0, 2**31, (1,))) + rank)
        return
    s = states[rank]
    version, internal, gauss = s["python"]
    random.setstate((version, tuple(internal), gauss))
    torch.set_rng_state(s["torch"])
    n = s["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    if "cuda" in s and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def gather_rng_states(world: int) -> list[dict]:
    """Every rank's :func:`rng_state`, in rank order (a collective when ``world > 1``)."""
    own = rng_state()
    if world == 1:
        return [own]
    import torch.distributed as dist

    out: list = [None] * world
    dist.all_gather_object(out, own)
    return out
