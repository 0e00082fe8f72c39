"""What a pre-training run is: :class:`PretrainConfig` (the schema of ``recipes/conf/pretrain/pretrain.yaml``),
the sim default run, and how ``amp=auto`` resolves on a device."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import torch

from mvp_tr.core.errors import UserError
from mvp_tr.mae.data import DataConfig
from mvp_tr.mae.model import MAEConfig

__all__ = ["PretrainConfig", "PAPER_SCHEDULES", "PAPER_BATCH", "mae_sim_config", "mae_sim_model_config", "resolve_amp",
           "schedule_of"]

AMP = ("auto", "bf16", "fp16", "fp32")


def mae_sim_model_config() -> MAEConfig:
    """The sim default's model: ViT-tiny/16 at 112 px with a 256-d, 2-block decoder."""
    return MAEConfig(arch="vit_tiny", img_size=112, decoder_embed_dim=256, decoder_depth=2, decoder_num_heads=8)


@dataclass
class PretrainConfig:
    """Everything :func:`mvp_tr.mae.engine.pretrain` needs, and the schema of ``recipes.pretrain``: its defaults
    (a short toy run: epochs 6, batch 64, blr 1.5e-4) are stated here only; the project's own run is
    :func:`mae_sim_config`, the paper's schedules :data:`PAPER_SCHEDULES`.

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
        threads: torch intra-op threads (None = leave as is). This, ``deterministic`` and the
            seeding hold while ``pretrain`` runs; the caller's settings are back when it returns.
        device: ``auto`` (``cuda:<local rank>`` if available, else cpu), ``cpu`` or ``cuda``.
        checkpoint_every: optimizer steps between checkpoints (a final one is always written).
        keep_checkpoints: how many to retain (>= 2).
        resume: ``auto`` (latest valid checkpoint of this run dir, else fresh), ``none``, or a path.
        log_every: steps between scalar log lines; logger: ``csv``, ``tensorboard``, ``wandb``, ``mlflow`` or ``none``.
        vis_every: steps between reconstruction pictures (0 = only at the end); vis_images: how many.
        nonfinite_tolerance: non-finite steps skipped before stopping (0 = stop at the first).
        time_limit_min: stop this many minutes after ``pretrain`` started, frame rendering and
            extraction included (at a step boundary, with a checkpoint and the export); None = no
            limit. The sim default sets 9 so that it keeps its 10-minute promise on a busy
            machine; the export's meta records the epochs actually done.
        progress: tqdm bar on rank 0.
        export: write ``encoder.pth`` / ``encoder.safetensors`` at the end.
    """

    model: MAEConfig = field(default_factory=mae_sim_model_config)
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
            raise UserError(f"amp={self.amp!r} must be one of {AMP}")
        if self.attention not in ("auto", "sdpa", "math"):
            raise UserError(f"attention={self.attention!r} must be auto, sdpa or math")
        if self.logger not in ("csv", "tensorboard", "wandb", "mlflow", "none"):
            raise UserError(f"logger={self.logger!r} must be csv, tensorboard, wandb, mlflow or none")
        for name in ("epochs", "batch_size", "accum_iter", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise UserError(f"{name}={getattr(self, name)} must be >= 1")
        if self.warmup_epochs > self.epochs:
            raise UserError(f"warmup_epochs={self.warmup_epochs} is longer than epochs={self.epochs}: the learning "
                            "rate would never reach its peak; set warmup_epochs <= epochs")
        if self.keep_checkpoints < 2:
            raise UserError(f"keep_checkpoints={self.keep_checkpoints} must be >= 2 (a failed save must "
                             "leave an older one)")

    def to_dict(self) -> dict:
        return asdict(self)


def mae_sim_config() -> PretrainConfig:
    """The sim default run (``python -m recipes.pretrain`` with no arguments).

    ViT-tiny/16 at 112 px with a 256-d × 2 decoder on 12,000 rendered sim frames, batch 128,
    4 epochs, base lr 1.5e-3 (10× MAE's: a short run needs a larger step), capped at 9 minutes
    (rendering included) so the whole run stays within 10 minutes on 2 cores. The frames are in
    memory, so they are cropped in-process (``num_workers=0``): a loader worker beside spinning
    OpenMP threads made this run 3-5x slower on 2 cores (see :mod:`mvp_tr.core.runtime`).
    """
    return PretrainConfig(data=DataConfig(num_workers=0), epochs=4, batch_size=128, blr=1.5e-3, warmup_epochs=0.5,
                          time_limit_min=9.0)


# The paper's pre-training schedules (Radosavovic et al. 2022, Sec. 4: "400 epochs for the combined
# Ego dataset; 1600 epochs for the HOI dataset", "the training recipe closely follows" MAE): MAE's
# base lr 1.5e-4 at an effective batch of 4096, 40 warm-up epochs, weight decay 0.05. They live in
# recipes/conf/pretrain/data/{ego,hoi}.yaml (tests/recipes/test_scale.py checks both against this table).
# A smaller batch keeps blr and scales the peak lr linearly, lr = blr x effective batch / 256 (MAE).
PAPER_BATCH = 4096
PAPER_SCHEDULES = {
    "ego": {"epochs": 400, "warmup_epochs": 40.0, "blr": 1.5e-4, "weight_decay": 0.05},
    "hoi": {"epochs": 1600, "warmup_epochs": 40.0, "blr": 1.5e-4, "weight_decay": 0.05},
}


def schedule_of(cfg: PretrainConfig, world: int = 1) -> str:
    """One line naming the schedule a run uses: the paper's of a dataset, the project's own (mae_sim), the
    toy top level of ``pretrain.yaml``, or another; with its epochs, warm-up, effective batch and
    peak lr, and how the batch relates to the paper's 4096.

    Example:
        >>> print(schedule_of(mae_sim_config()))
        mae_sim (laptop; not the paper's): 4 epochs, warm-up 0.5, effective batch 128, peak lr 7.50e-04
    """
    eff = cfg.batch_size * cfg.accum_iter * world
    lr = cfg.lr if cfg.lr is not None else cfg.blr * eff / 256
    base = f"{cfg.epochs} epochs, warm-up {cfg.warmup_epochs:g}, effective batch {eff}, peak lr {lr:.2e}"
    for name, sch in PAPER_SCHEDULES.items():
        if all(getattr(cfg, k) == v for k, v in sch.items()) and cfg.lr is None:
            scaled = ("the paper's batch" if eff == PAPER_BATCH else
                      f"the paper's batch {PAPER_BATCH} scaled to {eff}, lr by MAE's linear rule")
            return f"paper {name} (MVP/MAE): {base} ({scaled})"
    emb = mae_sim_config()
    if (cfg.epochs, cfg.batch_size, cfg.blr, cfg.warmup_epochs) == (emb.epochs, emb.batch_size, emb.blr, emb.warmup_epochs):
        return f"mae_sim (laptop; not the paper's): {base}"
    top = PretrainConfig.__dataclass_fields__
    if all(getattr(cfg, k) == top[k].default for k in ("epochs", "batch_size", "blr", "warmup_epochs")):
        return f"toy (pretrain.yaml's top level; not the paper's): {base}"
    return f"custom: {base}"


def resolve_amp(amp: str, device: torch.device) -> str:
    """``auto`` -> ``bf16`` on CUDA with bf16 or on an AMX / AVX512-BF16 CPU, else ``fp32``."""
    if amp != "auto":
        if amp == "fp16" and device.type != "cuda":
            raise UserError("amp=fp16 needs a CUDA device; use amp=bf16 or amp=fp32 on CPU")
        return amp
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        flags = ""
    return "bf16" if ("amx_bf16" in flags or "avx512_bf16" in flags) else "fp32"
