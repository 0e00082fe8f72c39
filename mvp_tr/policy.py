"""The MVP controller (paper §4, ir413/mvp ``PixelActor``) as a torchrl ``TensorDictModule``.

image feature ─ Linear(D→128) ─┐
                               ├─ concat(256) ─ MLP [256,128,64] with SELU after each hidden ─ Δq (+ gripper)
joint state  ─ Linear(s→128) ──┘

Inputs and outputs are in robot units (rad, normalised gripper); the module holds the
dataset's state / action statistics as buffers so the MLP works on standardised numbers.
``normalize=False`` with ``normalize_features=False`` feeds raw units as the MVP code does, but is
not MVP's code: four things still differ. ``mvp_exact=True`` (``controller.mvp_exact=true``) does
all four as ir413/mvp does them (``mvp/bc/actor.py``, ``mvp/bc/dataset.py``, ``configs/bc/real.yaml``):

1. the encoder's final LayerNorm stays trainable (MVP's ``freeze()`` leaves ``norm`` out): the
   controller holds it as parameters, set from the frozen encoder's norm by
   :func:`attach_final_norm`, applied to the normalised token it recovers from the cached feature;
2. the two projections keep PyTorch's default ``nn.Linear`` init (MVP initialises only the MLP,
   orthogonally, gains sqrt(2), sqrt(2), sqrt(2), 0.01, and leaves every bias at its default);
3. the gripper action is scaled by 0.2 for the loss (``gripper_scaling: 0.2``): the MLP's raw
   output is 0.2 x the gripper change, and the module's action scale (5 on the gripper) brings it
   back to robot units;
4. static frames are dropped (MVP's ``_filter_demo``: a step is kept when a joint moved more
   than 0.004 rad from the last kept step or the gripper changed) and each kept step's action is
   the next kept state minus its own (:func:`mvp_tr.bc.train.mvp_frames`).
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import MLP

from mvp_tr.config import ControllerConfig
from mvp_tr.core import keys

__all__ = ["MVPController", "make_policy", "controller_of", "attach_final_norm",
           "MVP_GRIPPER_SCALING"]

MVP_GRIPPER_SCALING = 0.2   # configs/bc/real.yaml: the gripper entry of the action target x 0.2


class MVPController(nn.Module):
    """Projections + SELU MLP. ``forward(feature [..., D], state [..., s]) -> action [..., a]``.

    Example:
        >>> c = MVPController(ControllerConfig(feature_dim=384))
        >>> c(torch.zeros(4, 384), torch.zeros(4, 8)).shape
        torch.Size([4, 8])
    """

    def __init__(self, cfg: ControllerConfig):
        super().__init__()
        self.cfg = cfg
        n_in = cfg.proj_dim * (int(cfg.use_image) + int(cfg.use_state))
        self.feature_proj = nn.Linear(cfg.feature_dim, cfg.proj_dim)
        self.state_proj = nn.Linear(cfg.state_dim, cfg.proj_dim)
        self.mlp = MLP(in_features=n_in, out_features=cfg.action_dim, num_cells=cfg.hidden,
                       activation_class=nn.SELU)
        stats = [("state", cfg.state_dim), ("action", cfg.action_dim)]
        # feature buffers only when used, so policies saved without them keep loading strictly
        for name, size in stats + ([("feature", cfg.feature_dim)] if cfg.normalize_features else []):
            self.register_buffer(f"{name}_loc", torch.zeros(size))
            self.register_buffer(f"{name}_scale", torch.ones(size))
        if cfg.mvp_exact:
            # the encoder's final LayerNorm (weight, bias), trainable, and the frozen copy the cached
            # feature was made with (norm0_*): identity, and not trained, until attach_final_norm sets them
            self.norm_weight = nn.Parameter(torch.ones(cfg.feature_dim), requires_grad=False)
            self.norm_bias = nn.Parameter(torch.zeros(cfg.feature_dim), requires_grad=False)
            self.register_buffer("norm0_weight", torch.ones(cfg.feature_dim))
            self.register_buffer("norm0_bias", torch.zeros(cfg.feature_dim))
            self.action_scale[-1] = 1.0 / MVP_GRIPPER_SCALING  # raw output 0.2 x gripper change -> robot units
        self._init_weights()

    def _init_weights(self) -> None:
        # MVP: orthogonal init of the MLP, gain sqrt(2) for hidden layers and 0.01 for the output layer.
        # Ours also initialises both projections so and zeroes every bias; mvp_exact leaves the
        # projections and all biases at PyTorch's default, as MVP's PixelActor.init_weights does.
        linears = [m for m in self.mlp.modules() if isinstance(m, nn.Linear)]
        for m in ([] if self.cfg.mvp_exact else [self.feature_proj, self.state_proj]) + linears:
            nn.init.orthogonal_(m.weight, gain=0.01 if m is linears[-1] else math.sqrt(2))
            if not self.cfg.mvp_exact:
                nn.init.zeros_(m.bias)

    @torch.no_grad()
    def set_final_norm(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        """``mvp_exact``: the frozen encoder's final LayerNorm ``weight, bias [D]``, kept trainable."""
        if not self.cfg.mvp_exact:
            raise ValueError("set_final_norm is mvp_exact's: this controller has no trainable final norm")
        weight, bias = weight.detach().float().reshape(-1), bias.detach().float().reshape(-1)
        if weight.numel() != self.cfg.feature_dim or bias.numel() != self.cfg.feature_dim:
            raise ValueError(f"final norm of size {weight.numel()} for a controller of feature_dim {self.cfg.feature_dim}")
        if weight.abs().min() < 1e-6:
            raise ValueError("the encoder's final LayerNorm has a zero scale: the normalised token cannot be "
                             "recovered from its cached feature, so mvp_exact cannot train that norm")
        for dst, src in ((self.norm_weight, weight), (self.norm_bias, bias), (self.norm0_weight, weight),
                         (self.norm0_bias, bias)):
            dst.copy_(src)
        self.norm_weight.requires_grad_(True)
        self.norm_bias.requires_grad_(True)

    @torch.no_grad()
    def set_statistics(self, state: torch.Tensor, action: torch.Tensor, eps: float = 1e-3,
                       feature: torch.Tensor | None = None) -> None:
        """Set the standardisation from training data ``state [N, s]``, ``action [N, a]`` and, with
        ``normalize_features``, ``feature [N, D]`` (required then).

        Scales are floored at ``eps``; a feature dimension's also at 1 % of the median feature
        spread, so a dimension nearly constant in the demos is not blown up at evaluation."""
        todo = [("state", state), ("action", action)] if self.cfg.normalize else []
        if self.cfg.normalize_features:
            if feature is None:
                raise ValueError("normalize_features=true needs the training features: it only works for policies "
                                 "trained on fixed (cached) features, not end to end")
            todo.append(("feature", feature))
        for name, x in todo:
            x = x.reshape(-1, x.shape[-1]).double()
            std = x.std(0, unbiased=False)
            floor = max(eps, 0.01 * float(std.median())) if name == "feature" else eps
            getattr(self, f"{name}_loc").copy_(x.mean(0).float())
            getattr(self, f"{name}_scale").copy_(std.clamp_min(floor).float())

    def forward(self, feature: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        parts = []
        if self.cfg.use_image:
            f = feature.float()
            if self.cfg.normalize_features:
                f = (f - self.feature_loc) / self.feature_scale
            if self.cfg.mvp_exact:  # the normalised token back from the frozen norm, then the trainable one
                f = self.norm_weight * ((f - self.norm0_bias) / self.norm0_weight) + self.norm_bias
            parts.append(self.feature_proj(f))                                            # [..., 128]
        if self.cfg.use_state:
            parts.append(self.state_proj((state.float() - self.state_loc) / self.state_scale))  # [..., 128]
        out = self.mlp(torch.cat(parts, dim=-1))                                          # [..., a]
        return out * self.action_scale + self.action_loc


def make_policy(cfg: ControllerConfig, *, camera: str = keys.DEFAULT_CAMERA,
                encoder: nn.Module | None = None, feature_in=None) -> TensorDictModule | TensorDictSequential:
    """Build the policy as a TensorDict module.

    Without ``encoder`` the policy reads ``("observation","feature",camera)`` (cached features, or an
    env wrapped in ``EncoderTransform``); with an encoder (scratch / finetune) it reads the uint8
    image and trains end to end.

    Args:
        cfg: controller architecture.
        camera: which camera's feature / image to read.
        encoder: an ``encoders.Encoder`` to prepend (its output size must be ``cfg.feature_dim``).
        feature_in: the key the controller reads its feature from instead of the camera's
            (``keys.PRIVILEGED``: the ``oracle_state`` contender, the task's privileged state).

    Example:
        >>> from tensordict import TensorDict
        >>> p = make_policy(ControllerConfig(feature_dim=16))
        >>> td = TensorDict({("observation", "feature", "wrist"): torch.zeros(2, 16),
        ...                  ("observation", "state"): torch.zeros(2, 8)}, [2])
        >>> p(td)["action"].shape
        torch.Size([2, 8])
    """
    if encoder is not None and cfg.normalize_features:  # its features are not fixed: no statistics to take
        cfg = replace(cfg, normalize_features=False)
    if feature_in is not None and encoder is not None:
        raise ValueError("feature_in replaces the encoder's feature: pass one or the other")
    controller = TensorDictModule(MVPController(cfg), in_keys=[feature_in or keys.feature_key(camera), keys.STATE],
                                  out_keys=[keys.ACTION])
    if encoder is None:
        return controller
    if getattr(encoder, "embed_dim", cfg.feature_dim) != cfg.feature_dim:
        raise ValueError(f"encoder embed_dim {encoder.embed_dim} != controller feature_dim {cfg.feature_dim}")
    from encoders.transform import EncoderModule  # the env's uint8 [..., H, W, 3] -> the encoder's [..., 3, H, W]

    enc = EncoderModule(encoder, in_keys=[keys.image_key(camera)], out_keys=[keys.feature_key(camera)])
    return TensorDictSequential(enc, controller)


def controller_of(policy: TensorDictModule | TensorDictSequential) -> MVPController:
    """The :class:`MVPController` inside a policy built by :func:`make_policy`."""
    for m in policy.modules():
        if isinstance(m, MVPController):
            return m
    raise ValueError("policy holds no MVPController: build it with mvp_tr.policy.make_policy")


def attach_final_norm(policy: TensorDictModule | TensorDictSequential, encoder) -> bool:
    """``controller.mvp_exact`` on a frozen encoder: give the controller a trainable copy of the
    encoder's final LayerNorm (MVP trains ``norm`` beside the controller). Returns whether one was
    attached: False when the controller is not ``mvp_exact``, or the policy holds its encoder (end
    to end, the encoder's own norm trains), or the encoder's feature does not end in a LayerNorm of
    its tokens (a ResNet, CLIP's projected feature, the oracle's state): then nothing changes."""
    c = controller_of(policy)
    if not c.cfg.mvp_exact or any(m is encoder for m in policy.modules()):
        return False
    backbone = getattr(encoder, "backbone", None)
    vit = getattr(backbone, "vit", None)
    norm = getattr(vit, "norm", None)
    if (not isinstance(norm, nn.LayerNorm) or not norm.elementwise_affine
            or getattr(backbone, "feature", None) not in ("cls", "mean")
            or not isinstance(getattr(vit, "fc_norm", nn.Identity()), nn.Identity)):
        return False
    c.set_final_norm(norm.weight, norm.bias)
    return True
