"""What a pre-training run shows while it runs: a tqdm bar (loss / lr / img/s) and torchrl scalars."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import mvp_tr.core  # noqa: F401  (the MUJOCO_GL default before torchrl's loggers import mujoco)

__all__ = ["Meter"]


class Meter:
    """The bar and the scalar log of one process (pass ``active=False`` on ranks other than 0).

    Args:
        logger: ``csv``, ``tensorboard``, ``wandb`` or ``mlflow`` (torchrl's loggers through ``get_logger``, under
            ``run_dir/logs/mae``: :func:`mvp_tr.results.log.make_logger`) or ``none``.
        run_dir: the run's folder.
        total, initial: steps of the run and steps already done (a resumed run).
        every: steps between scalar lines (and the last step).
        bar: show the tqdm bar.
        active: False makes every method a no-op.

    Example:
        >>> m = Meter("none", "run", total=2, initial=0, every=1, bar=False)
        >>> m.update(1, images=8, loss=0.5, lr=1e-4)
        >>> m.close()
    """

    def __init__(self, logger: str, run_dir: str | Path, *, total: int, initial: int, every: int,
                 bar: bool = True, active: bool = True):
        from tqdm.auto import tqdm

        self.total, self.every, self.active = total, every, active
        self.logger = _make_logger(logger, Path(run_dir)) if active else None
        self.bar = tqdm(total=total, initial=initial, desc="mae", unit="step", disable=not (bar and active))
        self._t, self._images = time.perf_counter(), 0

    def update(self, step: int, *, images: int, loss: float, lr: float, **scalars: float) -> None:
        """One optimizer step done; ``images`` is the total trained on (all ranks) since the start."""
        if not self.active:
            return
        self.bar.update(1)
        if step % self.every and step != self.total:
            return
        now = time.perf_counter()
        ips = (images - self._images) / max(now - self._t, 1e-9)
        self._t, self._images = now, images
        self.bar.set_postfix(loss=f"{loss:.4f}", lr=f"{lr:.2e}", ips=f"{ips:.1f} img/s")
        if self.logger is not None:
            for k, v in {"loss": loss, "lr": lr, "img_per_s": ips, **scalars}.items():
                self.logger.log_scalar(k, v, step=step)

    def close(self) -> None:
        self.bar.close()
        if self.logger is not None and hasattr(getattr(self.logger, "experiment", None), "close"):
            with contextlib.suppress(Exception):
                self.logger.experiment.close()


def _make_logger(kind: str, run_dir: Path):
    from mvp_tr.results.log import make_logger

    return make_logger(kind, run_dir / "logs", "mae")
