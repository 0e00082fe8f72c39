"""A run's scalars and videos through torchrl's loggers (``torchrl.record.loggers.get_logger``).

``recipes.compare`` (and every study cell) logs, under ``<run dir>/logs/compare``:

* ``bc/<alias>/loss`` and ``bc/<alias>/lr``, one point per BC epoch (:func:`mvp_tr.bc.train.train_bc`'s ``logger``);
* ``eval/<alias>/success`` per variation (step = the variation's index) and ``eval/<alias>/success_rate``;
* with ``logger.video=true``, every evaluation rollout as a video ``eval_<alias>_var<k>`` through torchrl's
  :class:`~torchrl.record.VideoRecorder` (:func:`trial_videos`).

``recipes.pretrain`` logs its MAE scalars the same way (``logs/mae``). The backend is ``logger.backend``:
``csv`` (default, no extra dependency: ``scalars/<name>.csv``), ``tensorboard``, ``wandb`` or ``mlflow``
(each its own package: one error naming it when it is missing), or ``none``. The CSV logger writes mp4
videos through ``torchcodec`` (and the system's FFmpeg); without it the videos are written as torch tensors
(``.pt``, ``[1, T, 3, H, W]`` uint8) and a warning says so.

Example:
    >>> import tempfile
    >>> log = make_logger("csv", tempfile.mkdtemp(), "compare")
    >>> log.log_scalar("bc/mae_sim/loss", 0.5, step=1)
    >>> type(log).__name__
    'CSVLogger'
"""

from __future__ import annotations

import importlib.util
import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from mvp_tr.core.errors import UserError

__all__ = ["BACKENDS", "check_logger", "make_logger", "log_trials", "trial_videos", "close_logger"]

log = logging.getLogger(__name__)

#: backend -> the package it needs (None: none beyond the core)
BACKENDS = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow", "none": None}


def check_logger(logger: Mapping | None, *, batched_or_remote: bool = False) -> None:
    """Refuse a ``logger`` section that cannot run (before any work): an unknown key or backend, a backend whose
    package is missing, or ``video`` where the rollouts run in other processes (``batched_or_remote``)."""
    cfg = dict(logger or {})
    unknown = sorted(set(cfg) - {"backend", "video"})
    if unknown:
        raise UserError(f"logger has no option {unknown[0]!r}; its options: backend, video")
    _require(cfg.get("backend", "csv"))
    if cfg.get("video") and batched_or_remote:
        raise UserError("logger.video=true records the rollouts of one evaluation env in this process: leave out "
                        "eval_envs= and ray.workers= (or logger.video=false)")


def _require(backend: str) -> None:
    if backend not in BACKENDS:
        raise UserError(f"logger.backend={backend!r} is unknown; choose one of {list(BACKENDS)}")
    package = BACKENDS[backend]
    if package is not None and importlib.util.find_spec(package) is None:
        need = (f"the {package} extra: pip install -e '.[{package}]' -c constraints.txt" if package == "tensorboard"
                else f"{package}: pip install {package}")
        raise UserError(f"the {backend} logger needs {need} (or use the csv logger)")


def make_logger(backend: str, log_dir: str | Path, experiment: str, *, video: bool = False):
    """torchrl's logger of ``backend`` writing under ``log_dir/experiment`` (None for ``"none"``).

    Raises:
        UserError: an unknown backend, or one whose package is not installed (naming the install line).
    """
    _require(backend)
    if backend == "none":
        return None
    from torchrl.record.loggers import CSVLogger, get_logger

    Path(log_dir).mkdir(parents=True, exist_ok=True)
    if backend == "csv" and video and importlib.util.find_spec("torchcodec") is None:
        log.warning("logger.video=true: torchcodec is not installed, so the CSV logger writes each video as a torch "
                    "tensor (.pt, [1, T, 3, H, W] uint8); pip install torchcodec (with FFmpeg) for mp4 files")
        return CSVLogger(exp_name=experiment, log_dir=str(log_dir), video_format="pt")
    return get_logger(backend, logger_name=str(log_dir), experiment_name=experiment)


def log_trials(logger, trials: Mapping[str, Sequence], prefix: str = "eval") -> None:
    """``<prefix>/<alias>/success`` per variation (step = its index) and ``<prefix>/<alias>/success_rate``."""
    if logger is None:
        return
    for alias, ts in trials.items():
        for t in ts:
            logger.log_scalar(f"{prefix}/{alias}/success", float(t.success), step=int(t.variation))
        if ts:
            logger.log_scalar(f"{prefix}/{alias}/success_rate", sum(t.success for t in ts) / len(ts), step=0)


def trial_videos(logger, image_key, *, fps: int = 5) -> Callable:
    """``after_trial(alias, variation, rollout)`` for :func:`mvp_tr.evaluate.evaluate_protocol`: each rollout's
    frames (``image_key``, uint8 ``[T, H, W, 3]``) through a :class:`~torchrl.record.VideoRecorder`, dumped as
    ``eval_<alias>_var<k>`` at step ``k``."""
    from torchrl.record import VideoRecorder

    recorder = VideoRecorder(logger, tag="eval", in_keys=[image_key], fps=fps)

    def after_trial(alias: str, variation: int, rollout) -> None:
        for step in rollout.unbind(0):
            recorder(step)
        recorder.dump(suffix=f"{alias}_var{variation:02d}", step=variation)

    return after_trial


def close_logger(logger) -> None:
    """Flush and close a logger (a no-op for None or one without ``close``)."""
    if logger is None:
        return
    try:
        logger.close()
    except Exception:  # a logger that cannot close cleanly must not lose the run's results
        log.exception("closing the %s", type(logger).__name__)
