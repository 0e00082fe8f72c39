"""MAE pre-training, shaped like the MAE repo's ``main_pretrain.py`` + ``engine_pretrain.py``:
:func:`setup` builds a run, :func:`train_one_epoch` trains (the rest of) one epoch, :func:`finish`
writes the last picture and the export; :func:`pretrain` runs the three, from a laptop smoke test
to torchrun DDP.

* AdamW β (0.9, 0.95), weight decay 0.05 with the shared no-decay rule and a per-iteration
  warm-up + cosine (:mod:`mvp_tr.optim`); lr = base_lr × effective batch / 256 (MAE).
* Gradient accumulation (``accum_iter``; DDP skips the all-reduce on inner micro-batches);
  bf16 autocast on CUDA and on CPUs with AMX/AVX512-BF16 (``amp=auto``), fp16 + GradScaler on
  old GPUs; a non-finite loss or gradient skips the step and stops.
* DDP under ``torchrun`` (gloo on CPU, NCCL on GPU) with a resumable distributed sampler; a
  plain ``python -m`` run is a world of one.
* Atomic checkpoints every N steps (model, optimizer, scaler, step, epoch, data position,
  per-rank RNG states, config) via :class:`mvp_tr.mae.checkpoints.CheckpointManager`; ``resume=auto``
  continues from the latest valid one, bit-exact on CPU in deterministic mode
  (``docs/reliability.md``, checkpoints and resume).
* tqdm bar (loss / lr / img/s), torchrl CSV or TensorBoard scalars, reconstruction PNGs
  (:mod:`mvp_tr.mae.recon`) and an encoder-only export (:mod:`mvp_tr.mae.export`).
* No hidden process state: threads, deterministic algorithms and the RNGs are set only while
  :func:`pretrain` runs (:func:`mvp_tr.core.runtime.torch_state`); process-wide settings such as
  the allocator's belong to the recipes' entry points (``recipes/cli.py``).
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path
from typing import Callable, Iterable, Iterator

import mvp_tr.core  # noqa: F401  (first: MUJOCO_GL default; torchrl's loggers import mujoco)
import torch  # noqa: E402

from mvp_tr.core.errors import UserError  # noqa: E402
from mvp_tr.core.runtime import FairShare, oversubscribed, torch_state, usable_cpus  # noqa: E402
from mvp_tr.mae.checkpoints import CheckpointManager  # noqa: E402
from mvp_tr.mae.config import PretrainConfig, resolve_amp  # noqa: E402
from mvp_tr.mae.data import BadDataError, ResumableDistributedSampler, build_dataset  # noqa: E402
from mvp_tr.mae.distributed import all_ranks, init_distributed, rank_zero_first  # noqa: E402
from mvp_tr.mae.export import encoder_meta, export_encoder  # noqa: E402
from mvp_tr.mae.meter import Meter  # noqa: E402
from mvp_tr.mae.model import MaskedAutoencoder, set_attention  # noqa: E402
from mvp_tr.mae.recon import normalise, save_reconstruction  # noqa: E402
from mvp_tr.mae.state import Progress, Run, resume, save_checkpoint  # noqa: E402
from mvp_tr.optim import lr_at, param_groups  # noqa: E402

__all__ = ["NonFiniteLossError", "pretrain", "setup", "train_one_epoch", "finish"]

Callback = Callable[[dict], None]


class NonFiniteLossError(RuntimeError):
    """The loss or gradient became NaN/inf: the step was not applied and training stopped."""


# ----------------------------------------------------------------------------- setup
def setup(cfg: PretrainConfig, run_dir: str | os.PathLike, *, echo: Callable[[str], None] = print
          ) -> tuple[Run, Progress]:
    """Build a run (``main_pretrain.py`` up to its epoch loop): device and process group, model, data,
    optimizer, logger, and the position of the checkpoint it resumes (or a fresh start).

    Seeds torch's global RNG (init with ``cfg.seed``, masking per rank) or sets it from the
    checkpoint: call it inside :func:`mvp_tr.core.runtime.torch_state` as :func:`pretrain` does.

    Example (what :func:`pretrain` does, less the time-limit message):
        >>> with torch_state(seed=cfg.seed):  # doctest: +SKIP
        ...     run, prog = setup(cfg, "runs/mae")
        ...     try:
        ...         while prog.step < run.total_steps and prog.epoch < cfg.epochs and not prog.out_of_time:
        ...             train_one_epoch(run, prog)
        ...     finally:
        ...         run.close()
        ...     summary = finish(run, prog)
    """
    from torch.nn.parallel import DistributedDataParallel as DDP
    from torch.utils.data import DataLoader

    t_start = time.perf_counter()
    run_dir = Path(run_dir)
    rank, world, dev = init_distributed(cfg.device)
    say = echo if rank == 0 else _silent
    cpus = usable_cpus()
    if dev.type == "cpu" and oversubscribed(torch.get_num_threads(), cfg.data.num_workers, cpus):
        say(f"warning: {torch.get_num_threads()} spinning OpenMP threads and data.num_workers="
            f"{cfg.data.num_workers} share {cpus} CPUs; the spinning starves the loader "
            "(measured 3-5x slower). Set data.num_workers=0 or export OMP_WAIT_POLICY=PASSIVE.")
    amp = resolve_amp(cfg.amp, dev)
    torch.manual_seed(cfg.seed)  # same init on every rank (DDP also broadcasts rank 0's)
    model = MaskedAutoencoder(cfg.model).to(dev)
    attention = cfg.attention if cfg.attention != "auto" else ("sdpa" if dev.type == "cuda" else "math")
    set_attention(model, attention)
    with rank_zero_first(rank, world):  # rank 0 renders / extracts the frames, the others then read them
        dataset, sources = build_dataset(cfg.data, cfg.model.img_size, progress=cfg.progress and rank == 0, echo=say)
    sampler = ResumableDistributedSampler(dataset, num_replicas=world, rank=rank, seed=cfg.seed)
    batches_per_epoch = (len(sampler) // cfg.batch_size) // cfg.accum_iter * cfg.accum_iter
    if batches_per_epoch == 0:
        raise UserError(f"{len(dataset)} images over {world} process(es) do not fill one step of batch_size="
                         f"{cfg.batch_size} x accum_iter={cfg.accum_iter}; lower batch_size or add data")
    steps_per_epoch = batches_per_epoch // cfg.accum_iter
    total_steps = cfg.epochs * steps_per_epoch
    if cfg.max_steps is not None:
        total_steps = min(total_steps, cfg.max_steps)
    eff_batch = cfg.batch_size * cfg.accum_iter * world
    peak_lr = cfg.lr if cfg.lr is not None else cfg.blr * eff_batch / 256
    optimizer = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=peak_lr, betas=(cfg.beta1, cfg.beta2),
                                  fused=dev.type in ("cpu", "cuda"))
    info = {**cfg.to_dict(), "world_size": world, "effective_batch": eff_batch, "dataset_size": len(dataset),
            "steps_per_epoch": steps_per_epoch}
    run = Run(cfg=cfg, run_dir=run_dir, rank=rank, world=world, device=dev, amp=amp, model=model, net=model,
              optimizer=optimizer, scaler=torch.amp.GradScaler(dev.type, enabled=amp == "fp16"),
              checkpoints=CheckpointManager(run_dir / "checkpoints", keep=cfg.keep_checkpoints), dataset=dataset,
              sources=sources, sampler=sampler, loader=None, batches_per_epoch=batches_per_epoch,
              steps_per_epoch=steps_per_epoch, total_steps=total_steps, peak_lr=peak_lr, info=info, say=say,
              t_start=t_start)
    prog = resume(run)
    if world > 1:
        run.net = DDP(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    workers = cfg.data.num_workers
    run.loader = DataLoader(dataset, batch_size=cfg.batch_size, sampler=sampler, num_workers=workers, drop_last=True,
                            pin_memory=dev.type == "cuda", generator=torch.Generator(),
                            persistent_workers=workers > 0,  # spawned once, not per epoch (torch import ~5 s)
                            multiprocessing_context="spawn" if workers > 0 else None)
    if rank == 0 and cfg.vis_images > 0:
        run.vis = torch.stack([dataset[(i % len(dataset), i)]["image"] for i in range(cfg.vis_images)])
    run.meter = Meter(cfg.logger, run_dir, total=total_steps, initial=prog.step, every=cfg.log_every,
                      bar=cfg.progress, active=rank == 0)
    say(f"MAE {cfg.model.arch} @ {cfg.model.img_size}px, decoder {cfg.model.decoder_embed_dim}x"
        f"{cfg.model.decoder_depth}, {len(dataset):,} images, {world} process(es), effective batch {eff_batch}, "
        f"lr {peak_lr:.2e}, {amp}, {attention} attention, {steps_per_epoch} steps/epoch, {run.total_steps} steps")
    return run, prog


# ----------------------------------------------------------------------------- one epoch
def train_one_epoch(run: Run, prog: Progress, callbacks: Iterable[Callback] = ()) -> None:
    """Train from ``prog``'s position to the end of its epoch (``engine_pretrain.train_one_epoch``),
    or until ``max_steps`` or the time limit; checkpoints, logs and pictures on the way.

    Args:
        run, prog: from :func:`setup`; ``prog`` is updated in place (at an epoch's end it points
            at the start of the next one).
        callbacks: called on every rank after every optimizer step with ``{"step", "epoch", "loss",
            "lr", "skipped_step", "model"}``.

    Raises:
        NonFiniteLossError: more non-finite steps than ``cfg.nonfinite_tolerance``.
        BadDataError: more unreadable images than ``cfg.data.max_skip_fraction`` allows.
    """
    cfg = run.cfg
    run.sampler.set_epoch(prog.epoch)
    run.sampler.start = prog.pos * cfg.batch_size
    batches = iter(run.loader)
    try:
        while prog.pos < run.batches_per_epoch and prog.step < run.total_steps:
            lr = lr_at(prog.epoch + prog.pos / run.batches_per_epoch, run.peak_lr, cfg.epochs, cfg.warmup_epochs,
                       cfg.min_lr)
            for g in run.optimizer.param_groups:
                g["lr"] = lr
            loss, gnorm, finite = _optimizer_step(run, prog, batches)
            prog.pos += cfg.accum_iter
            prog.step += 1
            if not finite:
                prog.nonfinite += 1
                run.say(f"non-finite loss/gradient at step {prog.step} (loss {loss}, grad norm {gnorm}): "
                        f"step skipped [{prog.nonfinite} so far]")
            for cb in callbacks:
                cb({"step": prog.step, "epoch": prog.epoch, "loss": loss, "lr": lr, "skipped_step": not finite,
                    "model": run.model})
            _check(run, prog, finite)
            prog.losses.append((prog.step, loss))
            epoch_end = prog.pos >= run.batches_per_epoch
            if cfg.time_limit_min is not None:
                late = (time.perf_counter() - run.t_start) / 60 >= cfg.time_limit_min
                prog.out_of_time = all_ranks(late, run.world, run.device)
            if prog.step % cfg.checkpoint_every == 0 or prog.step == run.total_steps or prog.out_of_time:
                save_checkpoint(run, prog, epoch_end)
            run.meter.update(prog.step, images=prog.seen * run.world, loss=loss, lr=lr,
                             epoch=prog.epoch + prog.pos / run.batches_per_epoch, skipped_images=prog.skipped,
                             grad_norm=gnorm)
            if cfg.vis_every and prog.step % cfg.vis_every == 0 and run.vis is not None:
                save_reconstruction(run.model, run.vis, run.run_dir / "recon" / f"step_{prog.step:07d}.png", cfg.seed)
            if epoch_end:
                prog.epoch, prog.pos = prog.epoch + 1, 0
            if epoch_end or prog.out_of_time:
                return
    finally:
        batches = None  # noqa: F841  (an exception's traceback would keep the loader's workers alive)


def _optimizer_step(run: Run, prog: Progress, batches: Iterator[dict]) -> tuple[float, float, bool]:
    """Forward/backward over ``accum_iter`` micro-batches, then the (skipped if non-finite) AdamW step.

    Returns the mean loss, the gradient norm and whether both were finite on every rank.
    """
    cfg, dev = run.cfg, run.device
    loss_sum = torch.zeros((), device=dev)
    for micro in range(cfg.accum_iter):
        try:
            batch = next(batches)
        except BadDataError as e:  # from a loader worker, the worker's traceback in its text: keep the message
            raise BadDataError(str(e).rstrip().splitlines()[-1].split("BadDataError: ", 1)[-1]) from None
        prog.skipped += int(batch["skipped"].sum())
        prog.seen += batch["image"].shape[0]
        x = normalise(batch["image"].to(dev, non_blocking=True))  # [B, 3, S, S]
        inner = run.world > 1 and micro < cfg.accum_iter - 1
        with run.net.no_sync() if inner else contextlib.nullcontext():  # all-reduce on the last micro-batch only
            with _autocast(run.amp, dev):
                loss, _, _ = run.net(x)
            run.scaler.scale(loss / cfg.accum_iter).backward()
        loss_sum += loss.detach().float()
    run.scaler.unscale_(run.optimizer)
    params = [p for p in run.model.parameters() if p.requires_grad]
    gnorm = torch.nn.utils.clip_grad_norm_(params, cfg.clip_grad or float("inf"))
    finite = all_ranks(bool(torch.isfinite(loss_sum)) and bool(torch.isfinite(gnorm)), run.world, dev)
    if finite or run.amp == "fp16":  # fp16: GradScaler skips inf steps itself and lowers the scale
        run.scaler.step(run.optimizer)
        run.scaler.update()
    run.optimizer.zero_grad(set_to_none=True)
    return float(loss_sum) / cfg.accum_iter, float(gnorm), finite


def _check(run: Run, prog: Progress, finite: bool) -> None:
    cfg = run.cfg
    if not finite and run.amp != "fp16" and prog.nonfinite > cfg.nonfinite_tolerance:
        raise NonFiniteLossError(
            f"loss or gradient became non-finite at step {prog.step} (epoch {prog.epoch}); the step was not "
            "applied and training stopped (no checkpoint was written for it). Lower blr/lr, set clip_grad, "
            f"check the data, or raise nonfinite_tolerance; resume=auto continues from "
            f"{run.checkpoints.latest() or 'scratch'}")
    bad = prog.skipped - prog.skipped_before
    if prog.seen >= 100 and bad > cfg.data.max_skip_fraction * prog.seen:
        raise BadDataError(f"{bad} of {prog.seen} images were unreadable (> data.max_skip_fraction="
                           f"{cfg.data.max_skip_fraction}); see the 'skipping bad image' lines and fix the data")


# ----------------------------------------------------------------------------- finish
def finish(run: Run, prog: Progress) -> dict:
    """The end of a run (rank 0): the final reconstruction picture and the encoder export; the summary."""
    cfg = run.cfg
    encoder = None
    epochs_done = round(prog.step / run.steps_per_epoch, 2)
    if run.rank == 0:
        if run.vis is not None:
            save_reconstruction(run.model, run.vis, run.run_dir / "recon" / "final.png", cfg.seed)
        if cfg.export:
            meta = encoder_meta(cfg.model, run.sources, frames=len(run.dataset), epochs=epochs_done, steps=prog.step)
            encoder = export_encoder(run.model, run.run_dir / "encoder.pth", meta)
            run.say(f"encoder written to {encoder} ({meta['description']})")
    return {"encoder": encoder, "steps": prog.step, "epochs": epochs_done, "frames": len(run.dataset),
            "losses": prog.losses, "skipped_images": prog.skipped, "resumed_from": prog.resumed_from,
            "run_dir": run.run_dir}


def pretrain(cfg: PretrainConfig, run_dir: str | os.PathLike, *, callbacks: Iterable[Callback] = (),
             echo: Callable[[str], None] = print) -> dict:
    """Pre-train a masked autoencoder; resumable, DDP-aware; returns a summary dict.

    Threads (``cfg.threads``), deterministic algorithms and the RNG states are the caller's again
    when it returns or raises.

    Args:
        cfg: a :class:`PretrainConfig`.
        run_dir: output folder (checkpoints/, logs/, recon/, encoder.pth).
        callbacks: called on every rank after every optimizer step with ``{"step", "epoch",
            "loss", "lr", "skipped_step", "model"}`` (hooks for tests and monitoring).
        echo: where rank 0 prints status lines.

    Returns:
        ``{"encoder": Path | None, "steps", "epochs", "frames", "losses": [(step, loss), ...],
        "skipped_images", "resumed_from", "run_dir"}``.

    Example:
        >>> summary = pretrain(PretrainConfig(data=DataConfig(root="frames/")), "runs/mae")  # doctest: +SKIP
    """
    with torch_state(threads=cfg.threads or None, deterministic=cfg.deterministic or None, seed=cfg.seed), \
            FairShare() as share:
        share.enabled = share.enabled and not cfg.deterministic  # an exact run keeps its thread count
        run, prog = setup(cfg, run_dir, echo=echo)
        try:
            while prog.step < run.total_steps and prog.epoch < cfg.epochs and not prog.out_of_time:
                train_one_epoch(run, prog, [*callbacks, lambda _: share.tick()])
        finally:
            run.close()
        if share.changes:
            run.say(f"threads followed the machine's other load (seconds in, threads): {share.changes}")
        if prog.out_of_time:
            run.say(f"time_limit_min={cfg.time_limit_min} reached at step {prog.step}/{run.total_steps}: stopping "
                    "(set time_limit_min=null for the full schedule; resume=auto would continue it)")
        return finish(run, prog)


# ----------------------------------------------------------------------------- helpers
def _silent(*_) -> None:
    pass


def _autocast(amp: str, dev: torch.device):
    if amp not in ("bf16", "fp16"):
        return contextlib.nullcontext()
    return torch.autocast(dev.type, dtype=torch.bfloat16 if amp == "bf16" else torch.float16)
