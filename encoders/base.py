"""``Encoder``: one nn.Module for every family — preprocessing from the entry, then the backbone.

An Encoder maps uint8 frames ``[..., 3, H, W]`` of any size to float32 features
``[..., embed_dim]`` (``[..., L, embed_dim]`` in ``patch`` mode). Frozen encoders (every family
but ``scratch``, unless ``finetune=True``) have ``requires_grad=False``, stay in eval mode through
``.train()``, run under ``torch.no_grad()`` (never inference mode: their outputs feed a trainable
policy) and, where the hardware has it, in bf16.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from .registry import EncoderCfg, get_entry
from .weights import apply_weights, fetch_published, read_weights

PRECISIONS = ("auto", "fp32", "bf16")


@functools.lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """True when this CPU has native bf16 matmuls (AMX or AVX512-BF16), read from ``/proc/cpuinfo``.

    torch has no public probe for these; without ``/proc/cpuinfo`` (not Linux) the answer is False,
    so ``precision="auto"`` stays fp32 (emulated bf16 matmuls run ~5x slower than fp32).
    """
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def has_fast_bf16(device: str | torch.device = "cpu") -> bool:
    """Whether ``device`` runs bf16 matmuls natively: a CUDA device with native bf16 (Ampere or
    newer; emulated bf16, e.g. on a V100 or T4, does not count; checked on the current CUDA device),
    or a CPU with AMX / AVX512-BF16 (:func:`cpu_has_bf16`). Where the model is decides, not what is
    visible."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)
    return device.type == "cpu" and cpu_has_bf16()


def resolve_precision(precision: str, *, trainable: bool, device: str | torch.device = "cpu") -> str:
    """``"auto"`` -> ``"bf16"`` for a frozen encoder on a device with fast bf16 (:func:`has_fast_bf16`:
    CUDA, or an AMX/AVX512-BF16 CPU), else ``"fp32"``.

    Trainable encoders stay fp32 under ``"auto"``; ask for ``"bf16"`` explicitly to train under autocast.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r}: expected one of {PRECISIONS}")
    if precision != "auto":
        return precision
    if trainable:
        return "fp32"
    return "bf16" if has_fast_bf16(device) else "fp32"


def bf16_mode(cfg: EncoderCfg) -> str:
    """How a frozen encoder runs at ``precision="bf16"``: ``"cast"`` (all weights bf16) where the
    entry asks for it (open_clip ViTs), else ``"autocast"``.

    ``"auto"`` runs as autocast. (A bf16 Linear path on torch-private oneDNN kernels was removed:
    on this project's CPU it ran at 0.33-0.41x the better public precision, benchmarks/README.md.)
    """
    return "cast" if cfg.bf16 == "cast" else "autocast"


class Encoder(nn.Module):
    """A registered encoder: ``forward(uint8 [..., 3, H, W]) -> float32 [..., embed_dim]``.

    Build it with :func:`encoders.create_encoder`; the attributes are public API:

    Attributes:
        name: canonical registry name (``mae_vit_small.mvp_hoi``).
        embed_dim: feature size D.
        feature: feature mode (``cls``, ``mean``, ``patch``, ``grid``, ``proj``, ``pre``, ``pool``).
        feature_shape: ``(D,)``, or ``(L, D)`` for ``patch``.
        cfg: the :class:`~encoders.registry.EncoderCfg` weight entry.
        weights: what was asked: ``"random"``, ``"published"`` or a path.
        weights_id: sha256 of the loaded file, or ``f"random-seed{seed}"``.
        weights_description: text for reports (``"random init (seed 0)"`` ...).
        trainable: True for scratch or ``finetune=True``.
        precision: ``"fp32"`` or ``"bf16"`` (resolved from ``"auto"``).
        fingerprint: stable hash of name, weights_id, preprocessing, feature mode and precision.
        backbone: the bare model on preprocessed float input ``[N, 3, S, S]``.
        chunk_size: frozen forward encodes at most this many frames at once (bounds memory).
        cpu_chunk_size: the same on CPU (8: faster per image there than larger batches).

    Example:
        >>> import torch
        >>> from encoders import create_encoder
        >>> enc = create_encoder("mae_vit_tiny", precision="fp32")
        >>> enc(torch.zeros(2, 5, 3, 96, 128, dtype=torch.uint8)).shape
        torch.Size([2, 5, 192])
    """

    def __init__(self, backbone: nn.Module, cfg: EncoderCfg, *, feature: str, weights: str, weights_id: str,
                 weights_description: str, trainable: bool, precision: str, feature_shape: tuple[int, ...]):
        super().__init__()
        self.backbone = backbone
        self.cfg = cfg
        self.name = cfg.name
        self.feature = feature
        self.embed_dim = int(feature_shape[-1])
        self.feature_shape = tuple(int(s) for s in feature_shape)
        self.weights = weights
        self.weights_id = weights_id
        self.weights_description = weights_description
        self.trainable = trainable
        self.precision = precision
        self.chunk_size = 64
        # On CPU smaller micro-batches are faster per image (activations stay in cache): ViT-B bf16
        # autocast 22.1 img/s at batch 8 vs 10.4 at 32 on an AMX CPU; frozen forward uses this there.
        self.cpu_chunk_size = 8
        # How a frozen bf16 encoder runs (None: fp32, or trainable under autocast).
        self.bf16_mode = bf16_mode(cfg) if precision == "bf16" and not trainable else None
        if self.bf16_mode == "cast":
            self.backbone.to(torch.bfloat16)
        mean = torch.tensor(cfg.mean if cfg.mean is not None else (0.0, 0.0, 0.0)).view(1, 3, 1, 1)
        std = torch.tensor(cfg.std if cfg.std is not None else (1.0, 1.0, 1.0)).view(1, 3, 1, 1)
        # Folded so that normalise = x * scale + shift on 0..255 input.
        self.register_buffer("_scale", 1.0 / (255.0 * std), persistent=False)
        self.register_buffer("_shift", -mean / std, persistent=False)
        if not trainable:
            self.requires_grad_(False)
            self.train(False)
        blob = json.dumps({"name": self.name, "weights_id": weights_id, "feature": feature, "precision": precision,
                           "pre": cfg.preprocessing()}, sort_keys=True, default=str)
        self.fingerprint = hashlib.sha256(blob.encode()).hexdigest()[:20]

    # ------------------------------------------------------------------ modes
    def train(self, mode: bool = True) -> Encoder:
        """Set train mode; a frozen encoder stays in eval mode (dropout/BN statistics fixed)."""
        return super().train(bool(mode) and self.trainable)

    def extra_repr(self) -> str:
        return (f"name={self.name}, feature={self.feature}, embed_dim={self.embed_dim}, weights={self.weights_description!r}, "
                f"trainable={self.trainable}, precision={self.precision}")

    # ------------------------------------------------------------------ preprocessing
    @property
    def input_size(self) -> int:
        """Side S of the square model input."""
        return self.cfg.input_size

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 ``[..., 3, H, W]`` -> float32 ``[N, 3, S, S]``, as the entry's authors preprocess.

        Resize (rule and interpolation from the entry), centre crop, then ``/255`` + mean/std
        (or float 0..255 for ``input_range="0-255"``). A frame already S×S skips resize and crop.

        Args:
            images: uint8 tensor ``[..., 3, H, W]``.
        """
        self._check_images(images)
        x = images.reshape(-1, *images.shape[-3:]).float()  # [N, 3, H, W], 0..255
        cfg, s = self.cfg, self.cfg.input_size
        h, w = x.shape[-2:]
        if (h, w) != (s, s) and x.shape[0] > 0:
            if cfg.resize == "shortest":
                r = cfg.resize_size or s
                nh, nw = (r, int(r * w / h)) if h <= w else (int(r * h / w), r)  # torchvision Resize(int)
            else:
                nh, nw = s, s
            if (nh, nw) != (h, w):
                x = F.interpolate(x, size=(nh, nw), mode=cfg.interpolation, align_corners=False, antialias=True)
                if cfg.interpolation == "bicubic":
                    x = x.clamp_(0.0, 255.0)  # PIL/uint8 semantics: bicubic overshoot is clipped
            if (nh, nw) != (s, s):
                if nh < s or nw < s:
                    raise ValueError(f"{self.name}: resize {h}x{w} -> {nh}x{nw} is smaller than the {s}px crop")
                top, left = int(round((nh - s) / 2.0)), int(round((nw - s) / 2.0))
                x = x[..., top:top + s, left:left + s]
        if cfg.input_range == "unit":
            x = x * self._scale + self._shift
        return x.contiguous()

    def _check_images(self, images) -> None:
        if not isinstance(images, torch.Tensor) or images.dtype != torch.uint8:
            got = images.dtype if isinstance(images, torch.Tensor) else type(images).__name__
            raise ValueError(f"{self.name} expects uint8 images [..., 3, H, W] (0..255), got {got}; "
                             "convert float frames with (x * 255).round().to(torch.uint8)")
        if images.ndim < 3 or images.shape[-3] != 3:
            raise ValueError(f"{self.name} expects images shaped [..., 3, H, W], got {tuple(images.shape)}")

    # ------------------------------------------------------------------ forward
    def encode_preprocessed(self, x: torch.Tensor) -> torch.Tensor:
        """The backbone on already preprocessed float ``[N, 3, S, S]`` -> float32 ``[N, *feature_shape]``, at this encoder's precision."""
        if self.bf16_mode == "cast":
            return self.backbone(x.to(torch.bfloat16)).float()
        if self.precision == "bf16":
            with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16):
                return self.backbone(x).float()
        return self.backbone(x).float()

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 ``[..., 3, H, W]`` -> float32 ``[..., *feature_shape]`` (preprocessing included).

        Args:
            images: uint8 frames, any leading batch dims, any H, W.
        """
        self._check_images(images)
        lead = images.shape[:-3]
        flat = images.reshape(-1, *images.shape[-3:])  # [N, 3, H, W]
        dev = self._scale.device
        if flat.shape[0] == 0:
            return torch.zeros(*lead, *self.feature_shape, device=images.device)
        if self.trainable:
            out = self.encode_preprocessed(self.preprocess(flat.to(dev)))
        else:
            step = self.cpu_chunk_size if dev.type == "cpu" else self.chunk_size
            with torch.no_grad():
                outs = [self.encode_preprocessed(self.preprocess(flat[i:i + step].to(dev)))
                        for i in range(0, flat.shape[0], step)]
            out = outs[0] if len(outs) == 1 else torch.cat(outs)
        return out.reshape(*lead, *self.feature_shape).to(images.device)

    def num_parameters(self) -> int:
        """Parameter count of the backbone."""
        return sum(p.numel() for p in self.backbone.parameters())


def create_encoder(name_or_alias: str, *, weights: str | Path = "random", finetune: bool = False, seed: int = 0,
                   precision: str = "auto", feature: str | None = None, device: str | torch.device = "cpu") -> Encoder:
    """Build a registered encoder with random, published or local weights.

    Args:
        name_or_alias: ``family_arch.tag``, ``family_arch`` (its default tag) or an alias
            (``mae``, ``clip``, ``imagenet``, ``r3m``, ``scratch`` ...; ``python -m encoders list``).
        weights: ``"random"`` (deterministic from ``seed``), ``"published"`` (verified download
            into the cache; offline it fails at once naming file, URL and cache path) or a
            path to a local checkpoint (``{"model": state_dict}``, a bare state dict, or a
            ``.safetensors`` file, which is preferred when it sits beside a ``.pth``).
        finetune: make a frozen family trainable (the paper's finetuning ablation).
        seed: seed of the random initialisation (every entry is built from it, also before
            loading weights, so no global RNG state leaks in or out).
        precision: ``"auto"`` (bf16 for frozen encoders where the hardware has it), ``"fp32"``
            or ``"bf16"``. Output is always float32.
        feature: feature mode (``cls``, ``mean``, ``patch``, ``grid`` for ViTs; ``proj``/``pre`` for CLIP);
            None = the entry's default.
        device: where the encoder runs (``"cpu"``, ``"cuda"``, ``"cuda:1"``); ``precision="auto"``
            follows it. Frames may come from any device; features return on the frames' device.

    Returns:
        An :class:`Encoder`.

    Raises:
        ValueError: unknown name, feature, precision or weights value.
        CheckpointError: a file that is missing, unsafe, corrupt, of the wrong hash or of the
            wrong architecture (the message names the file).

    Example:
        >>> import torch
        >>> from encoders import create_encoder
        >>> enc = create_encoder("scratch_convnet")
        >>> enc.trainable, enc(torch.zeros(4, 3, 64, 64, dtype=torch.uint8)).shape
        (True, torch.Size([4, 256]))
    """
    entry = get_entry(name_or_alias)
    cfg = entry.cfg
    feature = cfg.feature if feature is None else feature
    if feature not in cfg.feature_dims:
        raise ValueError(f"{cfg.name} has no feature mode {feature!r}; choose one of {sorted(cfg.feature_dims)}")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ValueError(f"seed must be an int, got {seed!r}")
    trainable = bool(cfg.trainable or finetune)
    device = torch.device(device)
    precision = resolve_precision(precision, trainable=trainable, device=device)
    if isinstance(weights, Path):
        weights = str(weights)
    if not isinstance(weights, str) or not weights:
        raise ValueError(f"weights must be 'random', 'published' or a file path, got {weights!r}")
    loaded = None  # read and check the file first: a bad file fails before anything is built
    if weights == "published":
        loaded = read_weights(entry, fetch_published(cfg), published=True)
    elif weights != "random":
        loaded = read_weights(entry, Path(weights).expanduser())
    if loaded is not None:
        cfg = loaded.cfg  # == entry.cfg unless the checkpoint declares its own input size
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        backbone = entry.build(cfg, feature)
    if loaded is None:
        weights_id, desc = f"random-seed{seed}", f"random init (seed {seed})"
    else:
        apply_weights(entry, backbone, loaded)
        weights_id, desc = loaded.sha256, loaded.description
        del loaded
    dim = cfg.feature_dims[feature]
    shape = ((cfg.input_size // cfg.params["patch_size"]) ** 2, dim) if feature == "patch" else (dim,)
    return Encoder(backbone, cfg, feature=feature, weights=weights, weights_id=weights_id, weights_description=desc,
                   trainable=trainable, precision=precision, feature_shape=shape).to(device)
