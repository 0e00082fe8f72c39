"""MAE pre-training loop: one function, :func:`pretrain`, from a laptop smoke test to torchrun DDP.

* AdamW β (0.9, 0.95), weight decay 0.05 except norms, biases, tokens and position embeddings;
  lr = base_lr × effective batch / 256; per-iteration linear warm-up then cosine (MAE).
* Gradient accumulation (``accum_iter``; DDP skips the all-reduce on inner micro-batches);
  bf16 autocast on CUDA and on CPUs with AMX/AVX512-BF16 (``amp=auto``), fp16 + GradScaler on
  old GPUs; a non-finite loss or gradient skips the step and stops (matrix C6).
* DDP under ``torchrun`` (gloo on CPU, NCCL on GPU) with a resumable distributed sampler; a
  plain ``python -m`` run is a world of one.
* Atomic checkpoints every N steps (model, optimizer, scaler, step, epoch, data position,
  per-rank RNG states, config) via :class:`mvp_tr.mae.checkpoints.CheckpointManager`; ``resume=auto``
  continues from the latest valid one, bit-exact on CPU in deterministic mode (C1, C2, C8–C10).
* tqdm bar (loss / lr / img/s), torchrl CSV or TensorBoard scalars, a reconstruction PNG every
  ``vis_every`` steps and at the end, and an encoder-only export (``encoder.pth`` + ``.safetensors``).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, List, Optional

import mvp_tr.core  # noqa: F401  (first: MUJOCO_GL default; torchrl's loggers import mujoco)
import torch  # noqa: E402

from mvp_tr.mae.checkpoints import (CheckpointManager, check_resume_config, gather_rng_states,  # noqa: E402
                                    set_rng_states)
from mvp_tr.mae.data import DataConfig, ResumableDistributedSampler, build_dataset  # noqa: E402
from mvp_tr.mae.model import (IMAGENET_MEAN, IMAGENET_STD, MAEConfig, MaskedAutoencoder,  # noqa: E402
                              set_attention)
from mvp_tr.core.runtime import keep_freed_memory, oversubscribed, usable_cpus  # noqa: E402

__all__ = ["PretrainConfig", "embedded_config", "NonFiniteLossError", "pretrain", "param_groups", "lr_at",
           "export_encoder",
           "resolve_amp", "embedded_model_config"]

AMP = ("auto", "bf16", "fp16", "fp32")


def embedded_model_config() -> MAEConfig:
    """The embedded default's model: ViT-tiny/16 at 112 px with a 256-d, 2-block decoder."""
    return MAEConfig(arch="vit_tiny", img_size=112, decoder_embed_dim=256, decoder_depth=2, decoder_num_heads=8)


@dataclass
class PretrainConfig:
    """Everything :func:`pretrain` needs. The defaults are ``recipes/conf/pretrain.yaml``'s top level
    (epochs 6, batch 64, blr 1.5e-4); the embedded default run is :func:`embedded_config`.

    Args:
        model: :class:`~mvp_tr.mae.model.MAEConfig`.
        data: :class:`~mvp_tr.mae.data.DataConfig`.
        epochs: passes over the data (the schedule is defined in epochs, MAE-style).
        max_steps: stop after this many optimizer steps (None = all epochs).
        batch_size: images per process per micro-batch.
        accum_iter: micro-batches per optimizer step (effective batch = batch × accum × world).
        blr: base lr; lr = blr × effective batch / 256 unless ``lr`` is set.
        lr, min_lr: absolute peak lr (overrides blr) and the cosine floor.
        warmup_epochs: linear warm-up length in (fractional) epochs.
        weight_decay, beta1, beta2: AdamW (MAE: 0.05, 0.9, 0.95).
        clip_grad: gradient-norm clip (None = off; the norm is still checked for finite values).
        amp: ``auto`` (bf16 where the hardware has it), ``bf16``, ``fp16`` (CUDA, GradScaler) or ``fp32``.
        attention: ``auto`` (fused SDPA on CUDA, explicit matmuls on CPU, where the fused
            backward is slow), ``sdpa`` or ``math``; same function, different kernels.
        seed: seeds init, masking (per rank) and the sampler.
        deterministic: ``torch.use_deterministic_algorithms(True)`` (exact-resume tests).
        threads: torch intra-op threads (None = leave as is).
        device: ``auto`` (``cuda:<local rank>`` if available, else cpu), ``cpu`` or ``cuda``.
        checkpoint_every: optimizer steps between checkpoints (a final one is always written).
        keep_checkpoints: how many to retain (>= 2).
        resume: ``auto`` (latest valid checkpoint of this run dir, else fresh), ``none``, or a path.
        log_every: steps between scalar log lines; logger: ``csv``, ``tensorboard`` or ``none``.
        vis_every: steps between reconstruction pictures (0 = only at the end); vis_images: how many.
        nonfinite_tolerance: non-finite steps skipped before stopping (0 = stop at the first).
        time_limit_min: stop this many minutes after ``pretrain`` started, frame rendering and
            extraction included (at a step boundary, with a checkpoint and the export); None = no
            limit. The embedded default sets 9 so that it keeps its 10-minute promise on a busy
            machine; the export's meta records the epochs actually done.
        progress: tqdm bar on rank 0.
        export: write ``encoder.pth`` / ``encoder.safetensors`` at the end.
    """

    model: MAEConfig = field(default_factory=embedded_model_config)
    data: DataConfig = field(default_factory=DataConfig)
    epochs: int = 6
    max_steps: Optional[int] = None
    batch_size: int = 64
    accum_iter: int = 1
    blr: float = 1.5e-4
    lr: Optional[float] = None
    min_lr: float = 0.0
    warmup_epochs: float = 1.0
    weight_decay: float = 0.05
    beta1: float = 0.9
    beta2: float = 0.95
    clip_grad: Optional[float] = None
    amp: str = "auto"
    attention: str = "auto"
    seed: int = 0
    deterministic: bool = False
    threads: Optional[int] = None
    device: str = "auto"
    checkpoint_every: int = 500
    keep_checkpoints: int = 3
    resume: str = "auto"
    log_every: int = 10
    logger: str = "csv"
    vis_every: int = 0
    vis_images: int = 8
    nonfinite_tolerance: int = 0
    time_limit_min: Optional[float] = None
    progress: bool = True
    export: bool = True

    def __post_init__(self):
        if isinstance(self.model, dict):
            self.model = MAEConfig(**self.model)
        if isinstance(self.data, dict):
            self.data = DataConfig(**self.data)
        if self.amp not in AMP:
            raise ValueError(f"amp={self.amp!r} must be one of {AMP}")
        if self.attention not in ("auto", "sdpa", "math"):
            raise ValueError(f"attention={self.attention!r} must be auto, sdpa or math")
        if self.logger not in ("csv", "tensorboard", "none"):
            raise ValueError(f"logger={self.logger!r} must be csv, tensorboard or none")
        for name in ("epochs", "batch_size", "accum_iter", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.keep_checkpoints < 2:
            raise ValueError(f"keep_checkpoints={self.keep_checkpoints} must be >= 2 (a failed save must "
                             "leave an older one)")

    def to_dict(self) -> dict:
        return asdict(self)


def embedded_config() -> PretrainConfig:
    """The embedded default run (``python -m recipes.pretrain`` with no arguments).

    ViT-tiny/16 at 112 px with a 256-d × 2 decoder on 12,000 rendered sim frames, batch 128,
    4 epochs, base lr 1.5e-3 (10× MAE's: a short run needs a larger step), capped at 9 minutes
    (rendering included) so the whole run stays within 10 minutes on 2 cores. The frames are in
    memory, so they are cropped in-process (``num_workers=0``): a loader worker beside spinning
    OpenMP threads made this run 3-5x slower on 2 cores (see :mod:`mvp_tr.core.runtime`).
    """
    return PretrainConfig(data=DataConfig(num_workers=0), epochs=4, batch_size=128, blr=1.5e-3, warmup_epochs=0.5,
                          time_limit_min=9.0)


class NonFiniteLossError(RuntimeError):
    """The loss or gradient became NaN/inf: the step was not applied and training stopped."""


def resolve_amp(amp: str, device: torch.device) -> str:
    """``auto`` -> ``bf16`` on CUDA with bf16 or on an AMX / AVX512-BF16 CPU, else ``fp32``."""
    if amp != "auto":
        if amp == "fp16" and device.type != "cuda":
            raise ValueError("amp=fp16 needs a CUDA device; use amp=bf16 or amp=fp32 on CPU")
        return amp
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        flags = ""
    return "bf16" if ("amx_bf16" in flags or "avx512_bf16" in flags) else "fp32"


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: decay on matrices, none on norms, biases, tokens and position embeddings.

    Example:
        >>> groups = param_groups(torch.nn.Linear(4, 2), 0.05)
        >>> [len(g["params"]) for g in groups], [g["weight_decay"] for g in groups]
        ([1, 1], [0.05, 0.0])
    """
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if p.ndim <= 1 or name.endswith(".bias") or "token" in name or "pos_embed" in name:
            no_decay.append(p)
        else:
            decay.append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def lr_at(epoch_f: float, peak: float, epochs: int, warmup_epochs: float, min_lr: float = 0.0) -> float:
    """Per-iteration schedule on fractional epochs: linear warm-up to ``peak``, then half-cosine.

    Example:
        >>> [round(lr_at(e, 1.0, 10, 2), 3) for e in (0, 1, 2, 6, 10)]
        [0.0, 0.5, 1.0, 0.5, 0.0]
    """
    if epoch_f < warmup_epochs:
        return peak * epoch_f / warmup_epochs
    t = (epoch_f - warmup_epochs) / max(epochs - warmup_epochs, 1e-8)
    return min_lr + (peak - min_lr) * 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0)))


def export_encoder(model: MaskedAutoencoder, path: str | os.PathLike, meta: dict) -> Path:
    """Write the encoder alone in the MAE/MVP container: ``{"model": sd, "meta": meta}`` + ``.safetensors``.

    The state dict is the timm ViT's own (``patch_embed``, ``cls_token``, ``pos_embed``, ``blocks``,
    ``norm``): timm and ``encoders.create_encoder("mae_vit_<arch>", weights=path)`` load it strictly.

    Example:
        >>> export_encoder(mae, "run/encoder.pth", {"description": "pretrained here"})  # doctest: +SKIP
    """
    import json

    from mvp_tr.core.checkpoint import atomic_save, save_state_dict_file

    path = Path(path)
    sd = {k: v.detach().cpu().contiguous().clone() for k, v in model.encoder.state_dict().items()}
    save_state_dict_file(sd, path.with_suffix(".safetensors"),
                         metadata={"meta": json.dumps(meta), "description": str(meta.get("description", ""))})
    atomic_save({"model": sd, "meta": meta}, path)
    return path


# ----------------------------------------------------------------------------- distributed
def _setup_distributed(device: str):
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    want_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device=cuda but no CUDA device is visible; use device=auto or device=cpu")
    dev = torch.device(f"cuda:{local}" if want_cuda else "cpu")
    if want_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if want_cuda else "gloo")
    return rank, world, dev


def _all_min(flag: bool, world: int, dev: torch.device) -> bool:
    if world == 1:
        return flag
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0], device=dev)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item() > 0)


def _make_logger(kind: str, run_dir: Path):
    if kind == "none":
        return None
    from torchrl.record.loggers import CSVLogger, TensorboardLogger

    if kind == "csv":
        return CSVLogger(exp_name="mae", log_dir=str(run_dir / "logs"))
    return TensorboardLogger(exp_name="mae", log_dir=str(run_dir / "logs"))


# ----------------------------------------------------------------------------- pictures
@torch.no_grad()
def save_reconstruction(model: MaskedAutoencoder, images: torch.Tensor, path: Path, seed: int = 0) -> Path:
    """PNG grid: originals / masked inputs / reconstructions (visible patches pasted), one column each.

    Uses its own noise generator, so it never moves the training RNG.
    """
    from torchvision.utils import save_image

    was_training = model.training
    model.eval()
    dev = next(model.parameters()).device
    x = _normalise(images.to(dev))
    g = torch.Generator(device="cpu").manual_seed(seed)
    noise = torch.rand(x.shape[0], model.num_patches, generator=g).to(dev)
    recon, mask_img = model.reconstruct(x, noise)
    mean = torch.tensor(IMAGENET_MEAN, device=dev).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=dev).view(1, 3, 1, 1)
    orig, recon = x * std + mean, recon * std + mean
    masked = orig * (1 - mask_img) + 0.5 * mask_img
    grid = torch.cat([orig, masked, recon]).clamp(0, 1).cpu()  # [3n, 3, S, S]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    save_image(grid, tmp, nrow=images.shape[0], padding=2)
    os.replace(tmp, path)
    model.train(was_training)
    return path


def _normalise(x: torch.Tensor) -> torch.Tensor:
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1) * 255
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1) * 255
    return (x.float() - mean) / std  # uint8 [B,3,S,S] -> normalised float


# ----------------------------------------------------------------------------- the loop
def pretrain(cfg: PretrainConfig, run_dir: str | os.PathLike, *, callbacks: List[Callable[[dict], None]] = (),
             echo: Callable[[str], None] = print) -> dict:
    """Pre-train a masked autoencoder; resumable, DDP-aware; returns a summary dict.

    Args:
        cfg: a :class:`PretrainConfig`.
        run_dir: output folder (checkpoints/, logs/, recon/, encoder.pth).
        callbacks: called on every rank after every optimizer step with ``{"step", "epoch",
            "loss", "lr", "skipped_step", "model"}`` (hooks for tests and monitoring).
        echo: where rank 0 prints status lines.

    Returns:
        ``{"encoder": Path | None, "steps", "epochs", "frames", "losses": [(step, loss), ...],
        "skipped_images", "resumed_from"}``.

    Example:
        >>> summary = pretrain(PretrainConfig(data=DataConfig(root="frames/")), "runs/mae")  # doctest: +SKIP
    """
    from torch.nn.parallel import DistributedDataParallel as DDP
    from torch.utils.data import DataLoader
    from tqdm.auto import tqdm

    t_start = time.perf_counter()  # time_limit_min counts from here (frame rendering included)
    run_dir = Path(run_dir)
    rank, world, dev = _setup_distributed(cfg.device)
    say = echo if rank == 0 else (lambda *_: None)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if dev.type == "cpu":
        keep_freed_memory()  # large activations are reused, not page-faulted in again (mvp_tr.core.runtime)
        cpus = usable_cpus()
        if oversubscribed(torch.get_num_threads(), cfg.data.num_workers, cpus):
            say(f"warning: {torch.get_num_threads()} spinning OpenMP threads and data.num_workers="
                f"{cfg.data.num_workers} share {cpus} CPUs; the spinning starves the loader "
                "(measured 3-5x slower). Set data.num_workers=0 or export OMP_WAIT_POLICY=PASSIVE.")
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True)
    amp = resolve_amp(cfg.amp, dev)

    torch.manual_seed(cfg.seed)  # same init on every rank (DDP also broadcasts rank 0's)
    model = MaskedAutoencoder(cfg.model).to(dev)
    attention = cfg.attention if cfg.attention != "auto" else ("sdpa" if dev.type == "cuda" else "math")
    set_attention(model, attention)
    ctx = torch.distributed.barrier if world > 1 else (lambda: None)
    if rank != 0:
        ctx()  # let rank 0 render / extract frames first
    dataset, counts = build_dataset(cfg.data, cfg.model.img_size, progress=cfg.progress and rank == 0, echo=say)
    if rank == 0 and world > 1:
        ctx()
    sampler = ResumableDistributedSampler(dataset, num_replicas=world, rank=rank, seed=cfg.seed)
    per_rank = len(sampler)
    batches_per_epoch = (per_rank // cfg.batch_size) // cfg.accum_iter * cfg.accum_iter
    if batches_per_epoch == 0:
        raise ValueError(f"{len(dataset)} images over {world} process(es) do not fill one step of batch_size="
                         f"{cfg.batch_size} x accum_iter={cfg.accum_iter}; lower batch_size or add data")
    steps_per_epoch = batches_per_epoch // cfg.accum_iter
    total_steps = cfg.epochs * steps_per_epoch
    if cfg.max_steps is not None:
        total_steps = min(total_steps, cfg.max_steps)
    eff_batch = cfg.batch_size * cfg.accum_iter * world
    peak_lr = cfg.lr if cfg.lr is not None else cfg.blr * eff_batch / 256

    fused = dev.type in ("cpu", "cuda")
    optimizer = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=peak_lr,
                                  betas=(cfg.beta1, cfg.beta2), fused=fused)
    scaler = torch.amp.GradScaler(dev.type, enabled=(amp == "fp16"))

    manager = CheckpointManager(run_dir / "checkpoints", keep=cfg.keep_checkpoints)
    run_info = {**cfg.to_dict(), "world_size": world, "effective_batch": eff_batch, "dataset_size": len(dataset),
                "steps_per_epoch": steps_per_epoch}
    step, epoch, pos, resumed_from, skipped_before = 0, 0, 0, None, 0
    found = manager.resolve(cfg.resume, warn=say)
    if found is not None:
        resumed_from, state = found
        check_resume_config(state.get("config", {}), run_info, resumed_from, warn=say)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scaler.load_state_dict(state["scaler"])
        step, epoch = int(state["step"]), int(state["epoch"])
        # the data position is kept in samples so a changed batch/world size resumes near the same place
        samples = int(state["samples_in_epoch"]) * int(state["config"].get("world_size", world)) // world
        pos = min(samples // cfg.batch_size // cfg.accum_iter * cfg.accum_iter, batches_per_epoch)
        if pos >= batches_per_epoch:
            epoch, pos = epoch + 1, 0
        set_rng_states(state["rng"], rank)
        skipped_before = int(state.get("skipped_images", 0))
        say(f"resumed from {resumed_from} (step {step}, epoch {epoch}, batch {pos})")
    else:
        torch.manual_seed(cfg.seed + 1000 * rank)  # masking noise differs per rank

    net = DDP(model, device_ids=[dev.index] if dev.type == "cuda" else None) if world > 1 else model
    loader = DataLoader(dataset, batch_size=cfg.batch_size, sampler=sampler, num_workers=cfg.data.num_workers,
                        drop_last=True, pin_memory=dev.type == "cuda", generator=torch.Generator(),
                        persistent_workers=cfg.data.num_workers > 0,  # spawned once, not per epoch (torch import ~5 s)
                        multiprocessing_context="spawn" if cfg.data.num_workers > 0 else None)
    logger = _make_logger(cfg.logger, run_dir) if rank == 0 else None
    vis = (torch.stack([dataset[(i % len(dataset), i)]["image"] for i in range(cfg.vis_images)])
           if rank == 0 and cfg.vis_images > 0 else None)
    autocast = (lambda: torch.autocast(dev.type, dtype=torch.bfloat16 if amp == "bf16" else torch.float16)) \
        if amp in ("bf16", "fp16") else contextlib.nullcontext
    params = [p for p in model.parameters() if p.requires_grad]

    def save_checkpoint(at_step: int, at_epoch: int, at_pos: int) -> None:
        rng = gather_rng_states(world)
        if rank == 0:
            manager.save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                          "scaler": scaler.state_dict(), "step": at_step, "epoch": at_epoch, "batch_in_epoch": at_pos,
                          "samples_in_epoch": at_pos * cfg.batch_size, "rng": rng, "config": run_info,
                          "versions": {"torch": str(torch.__version__)}, "skipped_images": skipped_total}, at_step)

    say(f"MAE {cfg.model.arch} @ {cfg.model.img_size}px, decoder {cfg.model.decoder_embed_dim}x"
        f"{cfg.model.decoder_depth}, {len(dataset):,} images, {world} process(es), effective batch {eff_batch}, "
        f"lr {peak_lr:.2e}, {amp}, {attention} attention, {steps_per_epoch} steps/epoch, {total_steps} steps")
    losses, skipped_total, seen, nonfinite = [], skipped_before, 0, 0
    bar = tqdm(total=total_steps, initial=step, desc="mae", disable=not (cfg.progress and rank == 0), unit="step")
    t_last, n_last = time.perf_counter(), 0
    out_of_time = False
    model.train()
    try:
        while step < total_steps and epoch < cfg.epochs:
            sampler.set_epoch(epoch)
            sampler.start = pos * cfg.batch_size
            it = iter(loader)
            while pos < batches_per_epoch and step < total_steps:
                lr = lr_at(epoch + pos / batches_per_epoch, peak_lr, cfg.epochs, cfg.warmup_epochs, cfg.min_lr)
                for g in optimizer.param_groups:
                    g["lr"] = lr
                loss_sum = torch.zeros((), device=dev)
                for micro in range(cfg.accum_iter):
                    batch = next(it)
                    skipped_total += int(batch["skipped"].sum())
                    seen += batch["image"].shape[0]
                    x = _normalise(batch["image"].to(dev, non_blocking=True))
                    sync = net.no_sync() if (world > 1 and micro < cfg.accum_iter - 1) else contextlib.nullcontext()
                    with sync:
                        with autocast():
                            loss, _, _ = net(x)
                        scaler.scale(loss / cfg.accum_iter).backward()
                    loss_sum += loss.detach().float()
                scaler.unscale_(optimizer)
                gnorm = torch.nn.utils.clip_grad_norm_(params, cfg.clip_grad or float("inf"))
                finite = _all_min(bool(torch.isfinite(loss_sum)) and bool(torch.isfinite(gnorm)), world, dev)
                pos += cfg.accum_iter
                step += 1
                if finite or amp == "fp16":  # fp16: GradScaler skips inf steps itself and lowers the scale
                    scaler.step(optimizer)
                    scaler.update()
                optimizer.zero_grad(set_to_none=True)
                loss_v = float(loss_sum) / cfg.accum_iter
                if not finite:
                    nonfinite += 1
                    say(f"non-finite loss/gradient at step {step} (loss {loss_v}, grad norm {float(gnorm)}): "
                        f"step skipped [{nonfinite} so far]")
                for cb in callbacks:
                    cb({"step": step, "epoch": epoch, "loss": loss_v, "lr": lr, "skipped_step": not finite,
                        "model": model})
                if not finite and amp != "fp16" and nonfinite > cfg.nonfinite_tolerance:
                    raise NonFiniteLossError(
                        f"loss or gradient became non-finite at step {step} (epoch {epoch}); the step was not "
                        "applied and training stopped (no checkpoint was written for it). Lower blr/lr, set "
                        "clip_grad, check the data, or raise nonfinite_tolerance; resume=auto continues from "
                        f"{manager.latest() or 'scratch'}")
                if seen >= 100 and skipped_total - skipped_before > cfg.data.max_skip_fraction * seen:
                    from mvp_tr.mae.data import BadDataError

                    raise BadDataError(f"{skipped_total - skipped_before} of {seen} images were unreadable "
                                       f"(> data.max_skip_fraction={cfg.data.max_skip_fraction}); see the "
                                       "'skipping bad image' lines and fix the data")
                losses.append((step, loss_v))
                epoch_end = pos >= batches_per_epoch
                if cfg.time_limit_min is not None:
                    out_of_time = _all_min((time.perf_counter() - t_start) / 60 >= cfg.time_limit_min, world, dev)
                if step % cfg.checkpoint_every == 0 or step == total_steps or out_of_time:
                    save_checkpoint(step, epoch + 1 if epoch_end else epoch, 0 if epoch_end else pos)
                if rank == 0:
                    bar.update(1)
                    if step % cfg.log_every == 0 or step == total_steps:
                        now = time.perf_counter()
                        ips = (seen * world - n_last) / max(now - t_last, 1e-9)
                        t_last, n_last = now, seen * world
                        bar.set_postfix(loss=f"{loss_v:.4f}", lr=f"{lr:.2e}", ips=f"{ips:.1f} img/s")
                        if logger is not None:
                            for k, v in (("loss", loss_v), ("lr", lr), ("img_per_s", ips),
                                         ("epoch", epoch + pos / batches_per_epoch),
                                         ("skipped_images", skipped_total), ("grad_norm", float(gnorm))):
                                logger.log_scalar(k, v, step=step)
                    if cfg.vis_every and step % cfg.vis_every == 0 and vis is not None:
                        save_reconstruction(model, vis, run_dir / "recon" / f"step_{step:07d}.png", cfg.seed)
                if epoch_end:
                    epoch, pos = epoch + 1, 0
                    break
                if out_of_time:
                    break
            if out_of_time:
                say(f"time_limit_min={cfg.time_limit_min} reached at step {step}/{total_steps}: stopping "
                    "(set time_limit_min=null for the full schedule; resume=auto would continue it)")
                break
    finally:
        it = loader = None  # drops the last references: the persistent workers shut down here, not at exit
    bar.close()
    encoder_path = None
    epochs_done = round(step / steps_per_epoch, 2)
    if rank == 0:
        if vis is not None:
            save_reconstruction(model, vis, run_dir / "recon" / "final.png", cfg.seed)
        if cfg.export:
            frames = len(dataset)
            src = ", ".join(f"{k} {v:,}" for k, v in counts.items())
            desc = (f"pretrained here on {frames:,} sim frames, {epochs_done:g} epochs" if set(counts) == {"sim"}
                    else f"pretrained here on {frames:,} frames ({src}), {epochs_done:g} epochs")
            g = cfg.model.img_size // cfg.model.patch_size
            meta = {"description": desc, "arch": "mae_" + cfg.model.arch if cfg.model.arch != "custom" else "custom",
                    "embed_dim": cfg.model.embed_dim, "depth": cfg.model.depth, "num_heads": cfg.model.num_heads,
                    "patch_size": cfg.model.patch_size, "img_size": cfg.model.img_size,
                    "pos_embed_shape": [1, 1 + g * g, cfg.model.embed_dim], "frames": frames, "sources": dict(counts),
                    "epochs": epochs_done, "steps": step, "mask_ratio": cfg.model.mask_ratio,
                    "norm_pix_loss": cfg.model.norm_pix_loss, "feature": "cls after final LayerNorm",
                    "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD)}
            encoder_path = export_encoder(model, run_dir / "encoder.pth", meta)
            say(f"encoder written to {encoder_path} ({desc})")
    if logger is not None and hasattr(logger, "experiment") and hasattr(logger.experiment, "close"):
        with contextlib.suppress(Exception):
            logger.experiment.close()
    return {"encoder": encoder_path, "steps": step, "epochs": epochs_done, "frames": len(dataset),
            "losses": losses, "skipped_images": skipped_total, "resumed_from": resumed_from, "run_dir": run_dir}
