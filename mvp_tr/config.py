"""The training pipeline's configuration: BC's schedule, its augmentation, the controller's architecture.

Plain dataclasses, validated in ``__post_init__`` and importing nothing heavy (no torch), so the
recipes' config schemas (:mod:`recipes.schema`) take their defaults from here: each default is stated
once, in these classes, and a recipe's YAML states only where the recipe departs from them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

__all__ = ["BCConfig", "AugmentConfig", "ControllerConfig", "PAPER_HIDDEN", "PICK_SINK_HIDDEN"]


@dataclass
class BCConfig:
    """BC hyper-parameters: MVP's (400 epochs with 40 of warm-up, batch 128, AdamW 1e-3 / 0.01).

    These defaults are the source of the compare config's ``bc`` section (``recipes/conf/compare.yaml``,
    schema ``recipes.schema.BC``; ``tests/recipes/test_schema.py`` keeps them equal).

    Args:
        epochs: passes over the data.
        batch_size: frames per step (MVP: 128).
        lr, weight_decay: AdamW (MVP: 1e-3, 0.01; no decay on norm / bias / tokens).
        warmup_epochs: linear warm-up length (from 0), then cosine to ``min_lr_ratio * lr``
            (:func:`mvp_tr.optim.lr_at`, per step).
        grad_clip: max grad norm, 0 = off (MVP default).
        seed: seeds init-independent randomness (batch order) while training; the caller's RNG
            states are back afterwards.
        precision: "auto" (bf16 autocast when training an encoder end to end on a CPU/GPU with
            fast bf16), "bf16" or "fp32".
    """

    epochs: int = 400
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_epochs: float = 40.0
    min_lr_ratio: float = 0.0
    grad_clip: float = 0.0
    seed: int = 0
    precision: str = "auto"

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"bc.epochs and bc.batch_size must be >= 1, got {self.epochs}, {self.batch_size}")
        if self.lr <= 0:
            raise ValueError(f"bc.lr must be > 0, got {self.lr}")
        if not 0 <= self.warmup_epochs <= self.epochs:
            raise ValueError(f"warmup_epochs={self.warmup_epochs:g} must be in [0, epochs={self.epochs}]: a longer "
                             "warm-up never reaches the peak learning rate; set warmup_epochs <= epochs")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ValueError(f"bc.precision must be auto, bf16 or fp32, got {self.precision!r}")


@dataclass(frozen=True)
class AugmentConfig:
    """What BC augments (all off by default; the compare config's ``augment:`` section).

    Args:
        copies: augmented copies per frame kept in the feature cache for frozen encoders (K).
        color_jitter: jitter strength s (0 = off).
        shift: random shift in pixels (0 = off).
        blur: probability of a gaussian blur (0 = off).
        grayscale: probability of grayscale (0 = off).
        joint_noise: std of gaussian noise on the proprio joints, in rad (0 = off).
        seed: seeds the cached copies (BC's own seed drives the on-the-fly draws).

    Example:
        >>> AugmentConfig(shift=8).pixels, AugmentConfig(joint_noise=0.01).pixels
        (True, False)
    """

    copies: int = 4
    color_jitter: float = 0.0
    shift: int = 0
    blur: float = 0.0
    grayscale: float = 0.0
    joint_noise: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if isinstance(self.copies, bool) or not isinstance(self.copies, int) or self.copies < 1:
            raise ValueError(f"augment.copies must be a positive integer, got {self.copies!r}")
        if isinstance(self.shift, bool) or not isinstance(self.shift, int) or self.shift < 0:
            raise ValueError(f"augment.shift must be a non-negative number of pixels, got {self.shift!r}")
        if not 0 <= self.color_jitter < 1:
            raise ValueError(f"augment.color_jitter must be in [0, 1), got {self.color_jitter!r}")
        for name in ("blur", "grayscale"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"augment.{name} is a probability in [0, 1], got {getattr(self, name)!r}")
        if self.joint_noise < 0:
            raise ValueError(f"augment.joint_noise is a std in rad (>= 0), got {self.joint_noise!r}")

    @property
    def pixels(self) -> bool:
        """Whether any pixel augmentation is on."""
        return bool(self.color_jitter or self.shift or self.blur or self.grayscale)

    def pixel_spec(self) -> dict | None:
        """What decides the cached copies (None without pixel augmentation: the plain cache)."""
        if not self.pixels:
            return None
        return {k: v for k, v in asdict(self).items() if k != "joint_noise"}


PAPER_HIDDEN = (256, 128, 64)
PICK_SINK_HIDDEN = (512, 256, 128)


@dataclass
class ControllerConfig:
    """Architecture of the controller; saved with every policy checkpoint.

    Args:
        feature_dim: image-feature size D (the encoder's ``embed_dim``).
        state_dim: proprio size (7 joints + gripper = 8 for the xArm7).
        action_dim: action size (delta joints + gripper = 8).
        hidden: MLP hidden sizes; the paper uses [256,128,64] ([512,256,128] for PickSink).
        proj_dim: size of each linear projection before the concat (128 in MVP).
        use_image / use_state: the paper's modality ablation (drop one input).
        normalize: standardise state and action with dataset statistics (off = MVP raw units).
        normalize_features: also standardise each feature dimension with the training frames'
            statistics (MVP feeds raw features; on ReachBlock the sim MAE went from 0/16 to
            16/16 with this, see docs/decisions.md). Applies to policies trained on fixed (cached)
            features; :func:`make_policy` turns it off whenever it prepends an encoder (trainable or
            not: BC then sees images, not features to take statistics of).
        mvp_exact: MVP's code exactly (the module docstring's four points): raw units (both
            normalisations off, whatever they are set to), a trainable copy of the frozen encoder's
            final LayerNorm, default-init projections, the gripper action x 0.2 in the loss, static
            frames dropped. Needs the xArm7's 7 joints + gripper (state and action of 8).
    """

    feature_dim: int
    state_dim: int = 8
    action_dim: int = 8
    hidden: Sequence[int] = field(default_factory=lambda: list(PAPER_HIDDEN))
    proj_dim: int = 128
    use_image: bool = True
    use_state: bool = True
    normalize: bool = True
    normalize_features: bool = True
    mvp_exact: bool = False

    def __post_init__(self):
        self.hidden = [int(h) for h in self.hidden]
        if self.mvp_exact:
            if self.state_dim != 8 or self.action_dim != 8:
                raise ValueError(f"controller.mvp_exact is MVP's xArm recipe: 7 joints + gripper (state and action of 8), "
                                 f"got state {self.state_dim}, action {self.action_dim}")
            self.normalize = self.normalize_features = False  # MVP feeds raw units
        if self.feature_dim <= 0 or self.state_dim <= 0 or self.action_dim <= 0:
            raise ValueError(f"controller sizes must be positive, got {self}")
        if not (self.use_image or self.use_state):
            raise ValueError("the controller needs at least one input: set use_image or use_state to true")

    def to_dict(self) -> dict:
        return asdict(self)
