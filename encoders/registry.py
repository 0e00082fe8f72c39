"""The encoder registry: weight entries (``EncoderCfg``) beside the code that builds them.

Names follow timm: ``family_arch.tag`` (``mae_vit_small.mvp_hoi``) or ``family_arch`` for an
architecture without published weights (``mae_vit_tiny``, ``scratch_resnet18``). An untagged name
of an architecture that has tags resolves to its default tag, as ``timm.create_model`` does
(``mae_vit_small`` -> ``mae_vit_small.mvp_hoi``). Short CLI aliases (``mae``, ``clip`` ...) point at
each family's paper comparison model.

A family file registers its entries at import time::

    register_encoder("mae_vit_small.mvp_hoi", aliases=("mvp_vits",), build=build_mae, load=load_vit,
                     family="mae", arch="vit_small", embed_dim=384, url=..., md5_prefix="fe6e30")
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch.nn as nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

RESIZE_RULES = ("resize", "shortest")
INTERPOLATIONS = ("bilinear", "bicubic")
INPUT_RANGES = ("unit", "0-255")
BF16_MODES = ("auto", "autocast", "cast")


@dataclass(frozen=True)
class EncoderCfg:
    """One weight entry: what to build, which file holds its weights and how its inputs look.

    Preprocessing is derived from these fields and nowhere else (``docs/design.md``, encoders).

    Attributes:
        name: canonical ``family_arch.tag`` name.
        family: ``mae``, ``clip``, ``imagenet``, ``r3m``, ``vip``, ``vc1``, ``dinov2`` or ``scratch``.
        arch: the architecture key inside the family (``vit_small``, ``resnet50`` ...).
        embed_dim: feature size of the default feature mode.
        feature: default feature mode (``cls`` = CLS token after the final LayerNorm).
        feature_dims: ``{mode: dim}`` for every supported mode (``patch`` gives ``[L, dim]``).
        input_size: side S of the square model input.
        resize: ``"resize"`` squashes any frame to S×S; ``"shortest"`` scales the shortest side to
            ``resize_size`` (keeping aspect) and centre-crops S×S. Either way a frame already S×S
            passes through unchanged.
        resize_size: shortest-side target for ``"shortest"`` (None = S).
        interpolation: ``bilinear`` or ``bicubic`` (antialiased, clamped to 0..255 like PIL).
        mean, std: per-channel normalisation applied after ``/255`` when ``input_range="unit"``.
        input_range: ``"unit"`` (``/255`` then mean/std here) or ``"0-255"`` (float 0..255 handed
            to the model, which normalises itself, as R3M/VIP expect).
        file, url, sha256, md5_prefix: the published file, where it is downloaded from and its
            pinned hash (md5 prefix = publisher's partial md5; sha256 recorded on first download).
        container_key: the entry of a torch container that holds the state dict (None = bare).
        allow_unexpected: key prefixes dropped from a checkpoint (decoder, mask_token, heads).
        licence, source: where the weights come from and under which licence.
        trainable: True for the scratch family (trains end to end with the policy).
        bf16: how the frozen encoder runs at ``precision="bf16"``: ``"autocast"`` (fp32 weights
            under bf16 autocast), ``"cast"`` (everything cast to bf16: open_clip ViTs, whose CPU
            autocast is 5-7x slower) or ``"auto"`` (= ``autocast``).
        paper: False for the "beyond the paper" entries.
        params: architecture hyper-parameters the loader checks a checkpoint's metadata against.
    """

    name: str
    family: str
    arch: str
    embed_dim: int
    feature: str = "cls"
    feature_dims: dict[str, int] = field(default_factory=dict)
    input_size: int = 224
    resize: str = "resize"
    resize_size: int | None = None
    interpolation: str = "bilinear"
    mean: tuple[float, float, float] | None = IMAGENET_MEAN
    std: tuple[float, float, float] | None = IMAGENET_STD
    input_range: str = "unit"
    file: str | None = None
    url: str | None = None
    sha256: str | None = None
    md5_prefix: str | None = None
    container_key: str | None = "model"
    allow_unexpected: tuple[str, ...] = ()
    licence: str = "unknown"
    source: str = ""
    trainable: bool = False
    bf16: str = "auto"
    paper: bool = True
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if self.resize not in RESIZE_RULES:
            raise ValueError(f"{self.name}: resize={self.resize!r}, expected one of {RESIZE_RULES}")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"{self.name}: interpolation={self.interpolation!r}, expected {INTERPOLATIONS}")
        if self.input_range not in INPUT_RANGES:
            raise ValueError(f"{self.name}: input_range={self.input_range!r}, expected {INPUT_RANGES}")
        if self.bf16 not in BF16_MODES:
            raise ValueError(f"{self.name}: bf16={self.bf16!r}, expected one of {BF16_MODES}")
        if not self.feature_dims:
            object.__setattr__(self, "feature_dims", {self.feature: self.embed_dim})
        if self.feature not in self.feature_dims:
            raise ValueError(f"{self.name}: default feature {self.feature!r} not in {sorted(self.feature_dims)}")

    @property
    def tag(self) -> str | None:
        """The part after the dot (``mvp_hoi``), None for an untagged entry."""
        return self.name.split(".", 1)[1] if "." in self.name else None

    @property
    def has_published(self) -> bool:
        """Whether the entry names a published file to download."""
        return self.url is not None

    def preprocessing(self) -> dict[str, Any]:
        """The fields that decide what the model sees (part of the feature-cache fingerprint)."""
        keys = ("input_size", "resize", "resize_size", "interpolation", "mean", "std", "input_range")
        return {k: getattr(self, k) for k in keys}

    def replace(self, **changes) -> EncoderCfg:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


# build(cfg, feature) -> nn.Module mapping preprocessed float [N, 3, S, S] to [N, D] (or [N, L, D])
BuildFn = Callable[[EncoderCfg, str], nn.Module]
# load(backbone, state_dict, meta, cfg, source) -> None; raises CheckpointError on any misfit
LoadFn = Callable[[nn.Module, dict, dict, EncoderCfg, str], None]


@dataclass(frozen=True)
class EncoderEntry:
    """A registered entry: the weight cfg plus its builder and its strict loader."""

    cfg: EncoderCfg
    build: BuildFn
    load: LoadFn | None


ENTRIES: dict[str, EncoderEntry] = {}
_ALIASES: dict[str, str] = {}
_ARCH_DEFAULT: dict[str, str] = {}


def register_encoder(name: str, *, aliases: tuple[str, ...] | list[str] = (), build: BuildFn,
                     load: LoadFn | None = None, arch_default: bool = False, **cfg_fields) -> EncoderCfg:
    """Register one weight entry (called by each family file at import time).

    Args:
        name: ``family_arch.tag`` or ``family_arch``.
        aliases: short names (``"mae"``) that resolve to this entry.
        build: ``build(cfg, feature) -> nn.Module``, randomly initialised from the global RNG
            (``create_encoder`` seeds it); maps preprocessed ``[N, 3, S, S]`` to features.
        load: ``load(backbone, state_dict, meta, cfg, source)``: strict load of a state dict;
            None means the entry cannot load files (none today).
        arch_default: make this the entry an untagged ``family_arch`` resolves to (else the
            first registered tag of that architecture).
        **cfg_fields: the :class:`EncoderCfg` fields (family, arch, embed_dim, url, ...).

    Returns:
        The registered :class:`EncoderCfg`.

    Example:
        >>> from encoders import list_encoders
        >>> "mae_vit_small.mvp_hoi" in list_encoders("mae")
        True
    """
    if name in ENTRIES or name in _ALIASES:
        raise ValueError(f"encoder {name!r} is registered twice")
    cfg = EncoderCfg(name=name, **cfg_fields)
    ENTRIES[name] = EncoderEntry(cfg, build, load)
    base = name.split(".", 1)[0]
    if "." in name and (arch_default or base not in _ARCH_DEFAULT):
        _ARCH_DEFAULT[base] = name
    for a in aliases:
        if a in _ALIASES or a in ENTRIES:
            raise ValueError(f"alias {a!r} of {name!r} is already taken")
        _ALIASES[a] = name
    return cfg


def list_encoders(family: str | None = None) -> list[str]:
    """Canonical names of all registered entries, sorted; ``family`` filters.

    Args:
        family: ``"mae"``, ``"clip"``, ``"imagenet"``, ``"r3m"``, ``"vip"``, ``"vc1"``,
            ``"dinov2"``, ``"scratch"`` or None for all.

    Example:
        >>> from encoders import list_encoders
        >>> list_encoders("scratch")[:2]
        ['scratch_convnet', 'scratch_resnet18']
    """
    families = sorted({e.cfg.family for e in ENTRIES.values()})
    if family is not None and family not in families:
        raise ValueError(f"unknown encoder family {family!r}; known families: {', '.join(families)}")
    return sorted(n for n, e in ENTRIES.items() if family is None or e.cfg.family == family)


def list_aliases() -> dict[str, str]:
    """``{alias: canonical name}`` for the CLI short names."""
    return dict(sorted(_ALIASES.items()))


def resolve_name(name_or_alias: str) -> str:
    """Canonical entry name of a name, an untagged arch name or an alias.

    Raises:
        ValueError: unknown name; the message lists close matches and the known names.
    """
    if not isinstance(name_or_alias, str):
        raise ValueError(f"encoder name must be a string, got {type(name_or_alias).__name__}")
    n = name_or_alias.strip()
    if n in ENTRIES:
        return n
    if n in _ALIASES:
        return _ALIASES[n]
    if n in _ARCH_DEFAULT:
        return _ARCH_DEFAULT[n]
    known = sorted([*ENTRIES, *_ALIASES, *_ARCH_DEFAULT])
    close = difflib.get_close_matches(n, known, n=4, cutoff=0.5)
    hint = f"did you mean {', '.join(close)}? " if close else ""
    raise ValueError(f"unknown encoder {name_or_alias!r}: {hint}known encoders: {', '.join(sorted(ENTRIES))}; "
                     f"aliases: {', '.join(sorted(_ALIASES))} (python -m encoders list)")


def get_entry(name_or_alias: str) -> EncoderEntry:
    """The registered :class:`EncoderEntry` of a name or alias (see :func:`resolve_name`)."""
    return ENTRIES[resolve_name(name_or_alias)]


def get_cfg(name_or_alias: str) -> EncoderCfg:
    """The :class:`EncoderCfg` of a name or alias, without building anything."""
    return get_entry(name_or_alias).cfg
