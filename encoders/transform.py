"""``EncoderTransform``: any registered encoder as a torchrl ``Transform``.

Images under ``in_keys`` (uint8 ``[..., 3, H, W]``) become features under ``out_keys``
(float32 ``[..., embed_dim]``). It follows torchrl's transform contract: ``_apply_transform`` per
key, ``_call`` on env steps, ``forward`` on replay-buffer samples and plain TensorDicts,
``_reset`` (without it reset TensorDicts would lack the features, stack notes §2) and an output
spec built from ``encoder.embed_dim``. Frozen encoders run under ``torch.no_grad()`` — never
``inference_mode``, whose tensors cannot feed a trainable policy — and stay in eval mode
through ``.train()``; trainable ones (scratch, ``finetune=True``) keep their graph.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _set_missing_tolerance

from mvp_tr.core.keys import feature_key, image_key

from .base import Encoder


def _as_list(keys) -> list:
    if isinstance(keys, (str, tuple)):
        return [keys]
    return list(keys)


class EncoderTransform(Transform):
    """Encode camera frames into features with a registered :class:`~encoders.base.Encoder`.

    Args:
        encoder: from :func:`encoders.create_encoder`.
        in_keys: image keys (default ``("observation", "image", "wrist")``); add the ``("next", ...)``
            twins for offline data / replay buffers.
        out_keys: feature keys, one per in_key (default ``("observation", "feature", "wrist")``).
        del_keys: drop the image keys after encoding (and from the observation spec).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from encoders import create_encoder, EncoderTransform
        >>> t = EncoderTransform(create_encoder("mae_vit_tiny", precision="fp32"))
        >>> td = TensorDict({("observation", "image", "wrist"): torch.zeros(4, 3, 64, 64, dtype=torch.uint8)}, [4])
        >>> t(td)["observation", "feature", "wrist"].shape
        torch.Size([4, 192])
    """

    def __init__(self, encoder: Encoder, in_keys: Sequence | None = None, out_keys: Sequence | None = None,
                 del_keys: bool = False):
        if not isinstance(encoder, Encoder):
            raise ValueError(f"EncoderTransform needs an encoders.Encoder (create_encoder(...)), got {type(encoder).__name__}")
        in_keys = [image_key("wrist")] if in_keys is None else _as_list(in_keys)
        out_keys = [feature_key("wrist")] if out_keys is None else _as_list(out_keys)
        if len(in_keys) != len(out_keys):
            raise ValueError(f"EncoderTransform: {len(in_keys)} in_keys but {len(out_keys)} out_keys; give one out_key per in_key")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.encoder = encoder
        self.del_keys = bool(del_keys)

    @property
    def embed_dim(self) -> int:
        """Feature size of the wrapped encoder."""
        return self.encoder.embed_dim

    def _apply_transform(self, images: torch.Tensor) -> torch.Tensor:
        return self.encoder(images)  # uint8 [..., 3, H, W] -> float32 [..., D]; no_grad inside when frozen

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        out = super()._call(next_tensordict)
        return out.exclude(*self.in_keys) if self.del_keys else out

    @dispatch(source="in_keys", dest="out_keys")
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Encode a plain TensorDict / replay-buffer sample (any batch dims)."""
        out = super().forward(tensordict)
        return out.exclude(*self.in_keys) if self.del_keys else out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for ik, ok in zip(self.in_keys, self.out_keys):
            if ik not in observation_spec.keys(True, True):
                continue
            s = observation_spec[ik]
            observation_spec[ok] = Unbounded(shape=(*s.shape[:-3], *self.encoder.feature_shape), dtype=torch.float32,
                                             device=s.device)
            if self.del_keys:
                del observation_spec[ik]
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(encoder={self.encoder.name}, embed_dim={self.embed_dim}, in_keys={self.in_keys}, "
                f"out_keys={self.out_keys}, del_keys={self.del_keys})")
