"""What a pre-training run is made of (:class:`Run`) and where it stands (:class:`Progress`), and their
round trip through a training checkpoint (:func:`save_checkpoint`, :func:`resume`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import torch

from mvp_tr.mae.checkpoints import CheckpointManager, check_resume_config, gather_rng_states, set_rng_states
from mvp_tr.mae.config import PretrainConfig
from mvp_tr.mae.data import ResumableDistributedSampler
from mvp_tr.mae.meter import Meter
from mvp_tr.mae.model import MaskedAutoencoder

__all__ = ["Run", "Progress", "save_checkpoint", "resume"]


@dataclass
class Run:
    """What :func:`mvp_tr.mae.engine.setup` builds for one run; ``train_one_epoch`` and ``finish`` use it."""

    cfg: PretrainConfig
    run_dir: Path
    rank: int
    world: int
    device: torch.device
    amp: str  # resolved: bf16, fp16 or fp32
    model: MaskedAutoencoder
    net: torch.nn.Module  # the model, DDP-wrapped when world > 1
    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    checkpoints: CheckpointManager
    dataset: Any
    sources: dict  # images per data source
    sampler: ResumableDistributedSampler
    loader: Any
    batches_per_epoch: int  # micro-batches, a multiple of accum_iter
    steps_per_epoch: int
    total_steps: int
    peak_lr: float
    info: dict  # the run's settings, as checkpoints record them
    say: Callable[[str], None]
    t_start: float  # when setup began: time_limit_min counts from here (frame rendering included)
    meter: Optional[Meter] = None
    vis: Optional[torch.Tensor] = None  # uint8 [vis_images, 3, S, S] for the pictures (rank 0)

    def close(self) -> None:
        """Shut the loader's persistent workers down now (not at exit); close the bar and the logger."""
        self.loader = None
        self.meter.close()


@dataclass
class Progress:
    """Where a run stands; a checkpoint records it beside the weights."""

    step: int = 0
    epoch: int = 0
    pos: int = 0  # micro-batches done in this epoch
    skipped: int = 0  # unreadable images replaced, the resumed run's included
    skipped_before: int = 0  # ... of which before this (re)start
    seen: int = 0  # images this process trained on since this (re)start
    nonfinite: int = 0
    losses: list = field(default_factory=list)  # [(step, loss)]
    resumed_from: Optional[Path] = None
    out_of_time: bool = False


def save_checkpoint(run: Run, prog: Progress, epoch_end: bool) -> None:
    """Write the run's training checkpoint at ``prog.step`` (rank 0; every rank must call it: the RNG states
    are gathered). ``epoch_end``: ``prog`` stands at the end of its epoch, recorded as the next one's start."""
    rng = gather_rng_states(run.world)  # a collective: every rank calls it
    if run.rank != 0:
        return
    epoch, pos = (prog.epoch + 1, 0) if epoch_end else (prog.epoch, prog.pos)
    run.checkpoints.save({"model": run.model.state_dict(), "optimizer": run.optimizer.state_dict(),
                          "scaler": run.scaler.state_dict(), "step": prog.step, "epoch": epoch, "batch_in_epoch": pos,
                          "samples_in_epoch": pos * run.cfg.batch_size, "rng": rng, "config": run.info,
                          "versions": {"torch": str(torch.__version__)}, "skipped_images": prog.skipped}, prog.step)


def resume(run: Run) -> Progress:
    """Load the checkpoint ``cfg.resume`` names into the run (weights, optimizer, scaler, this rank's RNG
    states) and return its position; with none, seed this rank's masking noise and start at 0."""
    cfg = run.cfg
    found = run.checkpoints.resolve(cfg.resume, warn=run.say)
    if found is None:
        torch.manual_seed(cfg.seed + 1000 * run.rank)  # masking noise differs per rank
        return Progress()
    path, state = found
    check_resume_config(state.get("config", {}), run.info, path, warn=run.say)
    run.model.load_state_dict(state["model"])
    run.optimizer.load_state_dict(state["optimizer"])
    run.scaler.load_state_dict(state["scaler"])
    # the data position is kept in samples so a changed batch/world size resumes near the same place
    samples = int(state["samples_in_epoch"]) * int(state["config"].get("world_size", run.world)) // run.world
    pos = min(samples // cfg.batch_size // cfg.accum_iter * cfg.accum_iter, run.batches_per_epoch)
    step, epoch = int(state["step"]), int(state["epoch"])
    if pos >= run.batches_per_epoch:
        epoch, pos = epoch + 1, 0
    set_rng_states(state["rng"], run.rank)
    skipped = int(state.get("skipped_images", 0))
    run.say(f"resumed from {path} (step {step}, epoch {epoch}, batch {pos})")
    return Progress(step=step, epoch=epoch, pos=pos, skipped=skipped, skipped_before=skipped, resumed_from=path)
