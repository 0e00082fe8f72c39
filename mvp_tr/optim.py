"""Optimiser pieces shared by BC (:mod:`mvp_tr.bc.train`) and MAE pre-training (:mod:`mvp_tr.mae.engine`).

* One weight-decay rule (:func:`param_groups`): AdamW decays weight matrices and kernels only —
  never norms, biases or other 1-d parameters, tokens (``cls_token``, ``mask_token``, ``reg_token``…)
  or position embeddings. It picks the same parameters as MAE's ``optim_factory.add_weight_decay``
  and the MVP BC trainer on every model of this project (the encoder zoo, the MAE, the controller).
* One schedule (:func:`lr_at`): linear warm-up from 0, then a half-cosine to a floor, read at any
  point of a run — fractional epochs for MAE (set per iteration, as MAE's ``lr_sched`` does),
  optimizer steps for BC (through :func:`warmup_cosine`, a ``LambdaLR``).
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["param_groups", "no_weight_decay", "lr_at", "warmup_cosine"]


def no_weight_decay(name: str, param: torch.Tensor) -> bool:
    """The rule: no decay on 1-d parameters (biases, norm scales) and on tokens / position embeddings.

    Example:
        >>> no_weight_decay("blocks.0.norm1.weight", torch.zeros(8)), no_weight_decay("cls_token", torch.zeros(1, 1, 8))
        (True, True)
        >>> no_weight_decay("blocks.0.attn.qkv.weight", torch.zeros(24, 8))
        False
    """
    leaf = name.rsplit(".", 1)[-1]
    return param.ndim <= 1 or "token" in leaf or "pos_embed" in leaf


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW parameter groups ``[decay, no decay]`` of ``model``'s trainable parameters (:func:`no_weight_decay`).

    Frozen parameters (``requires_grad=False``) are left out; the order inside each group is
    ``named_parameters()``'s, so optimizer states line up across runs.

    Example:
        >>> groups = param_groups(torch.nn.Linear(4, 2), 0.05)
        >>> [len(g["params"]) for g in groups], [g["weight_decay"] for g in groups]
        ([1, 1], [0.05, 0.0])
    """
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (no_decay if no_weight_decay(name, p) else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def lr_at(t: float, peak: float, total: float, warmup: float, min_lr: float = 0.0) -> float:
    """The learning rate at ``t`` (epochs or steps, any unit): linear warm-up from 0 to ``peak`` over
    ``warmup``, then a half-cosine from ``peak`` to ``min_lr`` at ``total`` (and ``min_lr`` after it).

    Example:
        >>> [round(lr_at(e, 1.0, 10, 2), 3) for e in (0, 1, 2, 6, 10)]
        [0.0, 0.5, 1.0, 0.5, 0.0]
    """
    if t < warmup:
        return peak * t / warmup
    progress = (t - warmup) / max(total - warmup, 1e-8)
    return min_lr + (peak - min_lr) * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def warmup_cosine(optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: float,
                  min_ratio: float = 0.0) -> torch.optim.lr_scheduler.LambdaLR:
    """:func:`lr_at` over optimizer steps as a ``LambdaLR``: step ``s`` runs at ``lr × lr_at(s, 1, …)``.

    Call ``scheduler.step()`` after every ``optimizer.step()``.

    Example:
        >>> opt = torch.optim.AdamW(torch.nn.Linear(2, 1).parameters(), lr=1.0)
        >>> sched = warmup_cosine(opt, total_steps=10, warmup_steps=2)
        >>> lrs = []
        >>> for _ in range(10):
        ...     lrs.append(round(sched.get_last_lr()[0], 3)); opt.step(); sched.step()
        >>> lrs
        [0.0, 0.5, 1.0, 0.962, 0.854, 0.691, 0.5, 0.309, 0.146, 0.038]
    """
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_at(step, 1.0, total_steps, warmup_steps, min_ratio))
