"""Behaviour cloning with torchrl's ``BCLoss``: on cached features or end to end on pixels.

The MVP recipe (ir413/mvp ``tools/train_bc.py``, ``configs/bc/real.yaml``): MSE on delta-joint
actions, AdamW lr 1e-3 / wd 0.01 with **no weight decay on norms, biases and tokens**, a
per-iteration cosine schedule with linear warm-up (40 of 400 epochs), batch 128, no grad clip.
The parameter groups and the schedule are :mod:`mvp_tr.optim`'s, shared with MAE pre-training.
One trainer serves every encoder: frozen ones are trained on cached features (the batch holds
``("observation","feature",cam)``), trainable ones (scratch, finetune) on the uint8 images.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.objectives import BCLoss
from tqdm.auto import tqdm

from mvp_tr.core import keys
from mvp_tr.core.errors import UserError
from mvp_tr.core.runtime import FairShare, torch_state
from mvp_tr.config import BCConfig
from mvp_tr.optim import param_groups, warmup_cosine
from mvp_tr.bc.saved import save_policy
from mvp_tr.policy import controller_of

__all__ = ['BCResult', 'train_bc', 'mvp_frames', 'refuse_evaluation_frames']


@dataclass
class BCResult:
    epoch_losses: list[float] = field(default_factory=list)
    steps: int = 0
    seconds: float = 0.0
    checkpoint: Path | None = None

    @property
    def first_loss(self) -> float:
        return self.epoch_losses[0]

    @property
    def final_loss(self) -> float:
        return self.epoch_losses[-1]


def _use_bf16(precision: str, trainable_encoder: bool, device: torch.device) -> bool:
    """bf16 autocast for BC: never for the controller alone under ``"auto"``; otherwise where the
    policy is (``precision="bf16"`` on a CPU, or fast bf16 on its device: ``encoders.has_fast_bf16``)."""
    if precision == "fp32" or (precision == "auto" and not trainable_encoder):
        return False
    from encoders import has_fast_bf16  # one definition of fast bf16 (a bf16 CUDA device, AMX / AVX512-BF16)

    if device.type == "cuda":
        return has_fast_bf16(device)
    return precision == "bf16" or has_fast_bf16(device)


def refuse_evaluation_frames(data: TensorDictBase, source: str = "the BC data") -> None:
    """Refuse training frames recorded at a fixed evaluation variation (test or val).

    Training data comes from random resets (``"variation"`` = -1); a frame with a variation id
    >= 0 (test 0..15, val 16..24, :func:`mvp_tr.core.keys.variation_id`) would leak the variations
    a model is judged or tuned on. Data without a ``"variation"`` key (imported datasets) passes.

    Raises:
        UserError: naming ``source`` and how many frames, at which variation ids.

    Example:
        >>> from tensordict import TensorDict
        >>> refuse_evaluation_frames(TensorDict({"variation": torch.full((4, 1), -1)}, [4]))
    """
    if keys.VARIATION not in data.keys():
        return
    var = torch.as_tensor(data.get(keys.VARIATION)).reshape(data.shape[0], -1)[:, 0]  # [N]
    bad = var >= 0
    if bad.any():
        ids = sorted(set(var[bad].tolist()))
        shown = ", ".join(map(str, ids[:8])) + (", ..." if len(ids) > 8 else "")
        raise UserError(f"{source} holds {int(bad.sum())} of {len(var)} frames recorded at evaluation variations "
                        f"(ids {shown}; test 0-{keys.NUM_VARIATIONS - 1}, val {keys.NUM_VARIATIONS}-"
                        f"{keys.NUM_VARIATIONS + keys.NUM_VAL_VARIATIONS - 1}): train only on random resets "
                        "(variation -1, set_variation(None)); re-collect or drop those episodes")


def _augmenter(augment, feature_key, image_key, copies: bool):
    """The per-batch augmentation of BC (None when nothing is on): a random cached copy per sample
    (frozen features), pixel augmentation on the fly (end to end), noise on the proprio input."""
    if augment is None or not (augment.pixels or augment.joint_noise):
        return None
    from mvp_tr.data.augment import augment_images

    def apply(batch: TensorDictBase) -> TensorDictBase:
        if copies:                                       # [B, K, ...] -> one of the K copies per sample
            f = batch.get(feature_key)
            pick = torch.randint(f.shape[1], (f.shape[0],))
            batch.set(feature_key, f[torch.arange(f.shape[0]), pick])
        elif augment.pixels and image_key is not None:   # end to end: augment the sampled frames
            chw = batch.get(image_key).permute(0, 3, 1, 2)  # the key's [B,H,W,3] -> augment's [B,3,H,W]
            batch.set(image_key, augment_images(chw, augment).permute(0, 2, 3, 1))
        if augment.joint_noise and keys.STATE in batch.keys(True):
            state = batch.get(keys.STATE)
            batch.set(keys.STATE, state + augment.joint_noise * torch.randn_like(state))
        return batch

    return apply


MVP_STATIC_THRESHOLD = 0.004  # rad: mvp/bc/dataset.py _filter_demo's pos_filter_thres


def mvp_frames(data: TensorDictBase, threshold: float = MVP_STATIC_THRESHOLD) -> TensorDictBase:
    """MVP's demo filter and actions (``mvp/bc/dataset.py``, ``_filter_demo`` then
    ``_compute_joint_action`` with ``frame_skip 0``), per episode: the first step is kept, and each
    later step when one of its 7 joints moved more than ``threshold`` from the last *kept* step or
    its gripper state changed; each kept step but the last gets the action ``state[next kept] -
    state[this]`` (all 8 entries, in robot units: the 0.2 gripper scaling is the controller's,
    :data:`mvp_tr.policy.MVP_GRIPPER_SCALING`); the last kept step has no next one and is dropped.

    Args:
        data: ``[N]`` frames with ``("observation","state")`` ``[N, 8]``, ``"episode"`` and ``"step"``
            (what :meth:`mvp_tr.data.EpisodeDataset.frames` and the feature cache give).

    Returns:
        The kept frames (every other key indexed with them) with the recomputed ``"action"``.

    Example (a static step between two moves: its motion goes to the step before it):
        >>> from tensordict import TensorDict
        >>> s = torch.tensor([[0.0] * 8, [0.001] + [0.0] * 7, [0.01] + [0.0] * 7])
        >>> td = TensorDict({("observation", "state"): s, "action": torch.zeros(3, 8),
        ...                  "episode": torch.zeros(3, dtype=torch.long), "step": torch.arange(3)}, [3])
        >>> out = mvp_frames(td)
        >>> out["step"].tolist(), out["action"][:, 0].tolist()
        ([0], [0.009999999776482582])
    """
    missing = [k for k in (keys.STATE, keys.EPISODE, keys.STEP) if k not in data.keys(include_nested=True)]
    if missing:
        raise KeyError(f"controller.mvp_exact drops static frames per episode and needs {missing} in the BC data")
    state = torch.as_tensor(data[keys.STATE]).double()
    if state.shape[-1] != 8:
        raise ValueError(f"controller.mvp_exact needs states of 7 joints + gripper, got {state.shape[-1]} entries")
    episode, step = torch.as_tensor(data[keys.EPISODE]).reshape(-1), torch.as_tensor(data[keys.STEP]).reshape(-1)
    order = sorted(range(len(step)), key=lambda i: (int(episode[i]), int(step[i])))
    rows, actions = [], []
    i = 0
    while i < len(order):
        j = i
        while j < len(order) and int(episode[order[j]]) == int(episode[order[i]]):
            j += 1
        kept = [order[i]]
        for k in order[i + 1:j]:
            prev = state[kept[-1]]
            if (state[k, :7] - prev[:7]).abs().max() > threshold or state[k, 7] != prev[7]:
                kept.append(k)
        for a, b in zip(kept, kept[1:]):
            rows.append(a)
            actions.append(state[b] - state[a])
        i = j
    if not rows:
        raise ValueError("controller.mvp_exact: no frame is left once the static ones are dropped (every episode "
                         "has one moving step at most)")
    out = data[torch.tensor(rows)]
    act = torch.as_tensor(data[keys.ACTION])
    out.set(keys.ACTION, torch.stack(actions).to(act.dtype))
    return out


def train_bc(policy: TensorDictModuleBase, data: TensorDictBase, cfg: BCConfig, *,
             out_dir: str | Path | None = None, progress: bool = True, meta: dict | None = None,
             source: str = "the BC data", augment=None, logger=None, log_prefix: str = "bc") -> BCResult:
    """Train ``policy`` (from :func:`mvp_tr.policy.make_policy`) by BC on ``data``.

    Args:
        policy: the policy; its ``in_keys`` say whether it reads features or images.
        data: ``[N]`` frames holding the policy's in_keys and ``"action"`` (memmap is fine:
            only the needed keys are gathered per batch).
        cfg: hyper-parameters.
        out_dir: if given, the trained policy is written there (``model.safetensors`` + ``config.json``:
            :func:`save_policy`).
        meta: extra plain data stored in the checkpoint (encoder name, weights id, ...).
        source: what ``data`` is (a dataset folder), named in errors.
        augment: an :class:`mvp_tr.config.AugmentConfig`, or None. For a policy on fixed
            features with pixel augmentation on, ``data``'s feature holds K copies per frame
            (``[N, K, D]``, from ``cached_features(augment=...)``) and each sample draws one; an
            end-to-end policy's frames are augmented per batch; ``joint_noise`` perturbs the
            proprio input. The draws follow ``cfg.seed``.
        logger: a torchrl logger (:func:`mvp_tr.results.log.make_logger`): ``<log_prefix>/loss`` and
            ``<log_prefix>/lr`` every epoch (step = the epoch, from 1), or None.

    Returns:
        :class:`BCResult` with the mean loss of every epoch.

    Raises:
        UserError: ``data`` holds frames recorded at an evaluation variation
            (:func:`refuse_evaluation_frames`).

    Example:
        >>> from tensordict import TensorDict
        >>> from mvp_tr.policy import ControllerConfig, make_policy
        >>> td = TensorDict({("observation", "feature", "wrist"): torch.randn(64, 16),
        ...                  ("observation", "state"): torch.randn(64, 8), "action": torch.randn(64, 8)}, [64])
        >>> r = train_bc(make_policy(ControllerConfig(feature_dim=16)), td, BCConfig(epochs=2, warmup_epochs=0), progress=False)
        >>> len(r.epoch_losses)
        2
    """
    refuse_evaluation_frames(data, source)
    mvp_exact = controller_of(policy).cfg.mvp_exact
    if mvp_exact:  # MVP drops static frames and takes actions from the states of the kept ones
        data = mvp_frames(data)
    needed = [*policy.in_keys, keys.ACTION]
    missing = [k for k in needed if k not in data.keys(include_nested=True)]
    if missing:
        raise KeyError(f"BC data lacks {missing}; it has {sorted(map(str, data.keys(True, True)))}")
    if data.batch_dims != 1 or data.shape[0] == 0:
        raise ValueError(f"BC data must be a non-empty [N] TensorDict, got batch size {tuple(data.shape)}")
    data = data.select(*needed)
    for k in needed:
        v = data.get(k)
        if v.is_floating_point() and not torch.isfinite(torch.as_tensor(v)).all():
            raise ValueError(f"BC data key {k} holds NaN or inf values: fix or drop those frames before training")
    controller = controller_of(policy)
    # the controller's own feature input, when the policy reads it from the data (fixed features);
    # an end-to-end policy computes it from pixels inside
    feature_key = next((m.in_keys[0] for m in policy.modules()
                        if isinstance(m, TensorDictModule) and m.module is controller), None)
    copies = bool(augment is not None and augment.pixels and feature_key is not None and feature_key in policy.in_keys)
    if copies and (data[feature_key].ndim < 3 or data[feature_key].shape[1] != augment.copies):
        raise ValueError(f"pixel augmentation on fixed features needs augment.copies={augment.copies} cached copies "
                         f"per frame ([N, K, D] at {feature_key}, from cached_features(augment=...)), got "
                         f"{list(data[feature_key].shape)}")
    feature = (torch.as_tensor(data[feature_key]) if controller.cfg.normalize_features and
               feature_key is not None and feature_key in policy.in_keys else None)
    if feature is not None and copies:  # statistics over every copy of every frame
        feature = feature.flatten(0, 1)
    controller.set_statistics(torch.as_tensor(data[keys.STATE]), torch.as_tensor(data[keys.ACTION]), feature=feature)

    own = {id(p) for p in controller.parameters()}
    trainable_encoder = any(p.requires_grad and id(p) not in own for p in policy.parameters())
    controller_only = all(id(p) in own for p in policy.parameters())
    device = next(policy.parameters()).device
    bf16 = _use_bf16(cfg.precision, trainable_encoder, device)
    if mvp_exact:  # MVP's MSE on its raw output: the target's gripper x 0.2 (our output / action_scale)
        def mvp_mse(pred, target):
            return ((pred - target) / controller.action_scale) ** 2

        loss_function = mvp_mse
    else:
        loss_function = "mse"
    with warnings.catch_warnings():
        # torchrl 0.15's BCLoss annotates actor_network(_params) but not the target_ name its base class checks
        # for, so every construction warns about a target network BC does not have: nothing for a user to do.
        warnings.filterwarnings("ignore", message="The name target_actor_network_params wasn't part of the annotations")
        loss_fn = BCLoss(policy, loss_function=loss_function)
    optim = torch.optim.AdamW(param_groups(policy, cfg.weight_decay), lr=cfg.lr)
    rb = TensorDictReplayBuffer(storage=TensorStorage(data), sampler=SamplerWithoutReplacement(shuffle=True),
                                batch_size=min(cfg.batch_size, data.shape[0]))
    steps_per_epoch = math.ceil(data.shape[0] / rb.batch_size)
    total = cfg.epochs * steps_per_epoch
    sched = warmup_cosine(optim, total, int(cfg.warmup_epochs * steps_per_epoch), cfg.min_lr_ratio)
    # Delta-joint actions are ~1e-2 rad, so Adam's second moments reach the denormal range,
    # where CPU float maths is ~100x slower: flush denormals to zero while training.
    # The controller alone is tiny: one thread beats a team (OpenMP sync costs more than the maths,
    # ~10x more on a loaded 2-core machine). End-to-end training keeps all threads. All three
    # settings, and the seeded RNG, are the caller's again when training returns or raises.
    with torch_state(seed=cfg.seed, flush_denormal=True, threads=1 if controller_only else None):
        image_key = next((k for k in policy.in_keys if isinstance(k, tuple) and k[:2] == ("observation", "image")), None)
        result = _fit(policy, rb, loss_fn, optim, sched, cfg, device, bf16, progress,
                      _augmenter(augment, feature_key, image_key, copies), logger, log_prefix)
    if out_dir is not None:
        result.checkpoint = save_policy(Path(out_dir), policy, bc=asdict(cfg),
                                        losses=result.epoch_losses, **(meta or {}))
    return result


def _fit(policy, rb, loss_fn, optim, sched, cfg: BCConfig, device, bf16: bool, progress: bool,
         augment=None, logger=None, log_prefix: str = "bc") -> BCResult:
    result, t0 = BCResult(), time.perf_counter()
    policy.train()
    bar = tqdm(range(cfg.epochs), desc="BC", unit="ep", disable=not progress, leave=False)
    with FairShare() as share:  # end to end on every thread: a fair share when the machine is shared
        for epoch in bar:
            _epoch(policy, rb, loss_fn, optim, sched, cfg, device, bf16, augment, result, epoch, share)
            bar.set_postfix(loss=f"{result.epoch_losses[-1]:.3g}", lr=f"{sched.get_last_lr()[0]:.2g}")
            if logger is not None:
                logger.log_scalar(f"{log_prefix}/loss", result.epoch_losses[-1], step=epoch + 1)
                logger.log_scalar(f"{log_prefix}/lr", sched.get_last_lr()[0], step=epoch + 1)
    policy.eval()
    result.seconds = time.perf_counter() - t0
    return result


def _epoch(policy, rb, loss_fn, optim, sched, cfg: BCConfig, device, bf16: bool, augment, result: BCResult,
           epoch: int, share: FairShare) -> None:
    """One pass over ``rb``; appends its mean loss to ``result.epoch_losses``."""
    running, n = 0.0, 0
    for batch in rb:
        share.tick()
        if augment is not None:
            batch = augment(batch)
        batch = batch.to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            loss = loss_fn(batch)["loss_bc"]
        if not torch.isfinite(loss):
            raise FloatingPointError(f"BC loss became {loss.item()} at epoch {epoch}: lower bc.lr "
                                     "or check the data for NaN (nothing was saved)")
        optim.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        optim.step()
        sched.step()
        running += loss.item() * batch.shape[0]
        n += batch.shape[0]
        result.steps += 1
    result.epoch_losses.append(running / n)

