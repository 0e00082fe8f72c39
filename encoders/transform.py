"""``EncoderTransform``: any registered encoder as a torchrl ``Transform``.

Images under ``in_keys`` become features under ``out_keys`` (float32 ``[..., embed_dim]``). Frames
come in torchrl's pixel layouts: uint8 ``[..., H, W, 3]`` as our envs and ``GymEnv(from_pixels=True)``
emit them, or float ``[..., 3, H, W]`` in [0, 1] as ``ToTensorImage`` (and ``Resize`` after it) leaves
them; the shape tells the layout (a frame that fits both or neither is one ``ValueError``), the dtype
the range. The other two combinations (uint8 channels first, float channels last, as torchrl's
mock envs emit) are read the same way. The transform brings them
to uint8 ``[..., 3, H, W]``, the :class:`~encoders.base.Encoder`'s input, which does all preprocessing
from there (one definition per weight entry). :class:`EncoderModule` does the same inside a policy.

It follows torchrl's transform contract: ``_apply_transform`` per key, ``_call`` on env steps,
``forward`` on replay-buffer samples and plain TensorDicts, ``_reset`` (reset TensorDicts carry
the features too), an output spec built from ``encoder.embed_dim``, and with ``del_keys=True`` the
image keys are removed from the TensorDict it is given (in place) and from the spec. Frozen
encoders run under ``torch.no_grad()`` — never ``inference_mode``, whose tensors cannot feed a
trainable policy — and stay in eval mode through ``.train()``; trainable ones (scratch,
``finetune=True``) keep their graph.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from mvp_tr.core.keys import feature_key, image_key

from .base import Encoder


def _as_list(keys) -> list:
    if isinstance(keys, (str, tuple)):
        return [keys]
    return list(keys)


def _channels_last(shape, dtype: torch.dtype, where: str) -> bool:
    """True for ``[..., H, W, 3]``, False for ``[..., 3, H, W]``; anything else is one ``ValueError``.

    The shape decides, never a guess: frames whose last and third-to-last dims are both 3 are
    ambiguous and refused, as are frames where neither is (a channels-first uint8 frame through
    ``ToTensorImage`` comes out ``[W, 3, H]``). The dtype gives the range: integer 0..255, float [0, 1]."""
    shape = tuple(shape)
    if dtype == torch.bool or dtype.is_complex:
        raise ValueError(f"EncoderTransform: {where} is {dtype}; expected uint8 frames (0..255) or float frames "
                         "in [0, 1] (ToTensorImage's output)")
    last, first = len(shape) >= 3 and shape[-1] == 3, len(shape) >= 3 and shape[-3] == 3
    if last != first:
        return last
    if last:
        why = "ambiguous: its last and third-to-last dims are both 3"
    elif len(shape) >= 3 and shape[-2] == 3:
        why = ("channels in the middle: ToTensorImage was given channels-first frames; give it the env's uint8 "
               "[..., H, W, 3]")
    else:
        why = "no dim of 3 channels where RGB frames have one (repeat grayscale frames to 3 channels first)"
    raise ValueError(f"EncoderTransform: {where} is {dtype} {shape}, {why}; expected RGB frames [..., 3, H, W] or "
                     "[..., H, W, 3]: uint8 [..., H, W, 3] as the envs emit, or float [..., 3, H, W] in [0, 1] as "
                     "ToTensorImage leaves them")


def encoder_input(images: torch.Tensor, *, warned: bool = True) -> tuple[torch.Tensor, bool]:
    """Frames as the env or ``ToTensorImage`` give them -> uint8 ``[..., 3, H, W]``, the encoder's input.

    Integer frames are read as 0..255, float ones as [0, 1] (rounded to ``x * 255``, exact for
    ``ToTensorImage`` of uint8 frames), either in ``[..., H, W, 3]`` or ``[..., 3, H, W]`` (the shape
    decides; an ambiguous one is a ``ValueError``); out-of-range values are clipped, with a warning
    unless ``warned``. Returns the frames and whether a warning was given by now.

    Example:
        >>> x = torch.randint(0, 256, (2, 8, 8, 3), dtype=torch.uint8)
        >>> y, _ = encoder_input(x)
        >>> y.shape, torch.equal(encoder_input(y.float() / 255)[0], y)
        (torch.Size([2, 3, 8, 8]), True)
    """
    if not isinstance(images, torch.Tensor):
        raise ValueError(f"EncoderTransform expects image tensors, got {type(images).__name__}")
    if _channels_last(images.shape, images.dtype, "an image"):
        # [..., H, W, 3] -> [..., 3, H, W], contiguous: the encoder sees the bytes a stored channels-first
        # frame gives it (the feature cache's), not a channels-last stride whose kernels round differently
        images = images.movedim(-1, -3).contiguous()
    if images.dtype == torch.uint8:
        return images, warned
    top = 1 if images.is_floating_point() else 255
    images = images.detach()
    if not warned and images.numel() and bool((images.amin() < 0) | (images.amax() > top)):
        warned = True
        warnings.warn(f"EncoderTransform: {images.dtype} frames outside [0, {top}] are clipped (float frames are read "
                      "as [0, 1], torchrl's ToTensorImage convention; pass uint8, or divide 0..255 floats by 255)",
                      stacklevel=3)
    if top == 1:
        return images.clamp(0.0, 1.0).mul(255.0).round().to(torch.uint8), warned  # exact for uint8 / 255
    return images.clamp(0, min(255, torch.iinfo(images.dtype).max)).to(torch.uint8), warned


def _delete(container, keys) -> None:
    """Delete ``keys`` from a TensorDict or Composite, then the parents they leave empty (never ``"next"``)."""
    for key in keys:
        if container.get(key, None) is None:
            continue
        del container[key]
        key = key if isinstance(key, tuple) else (key,)
        for n in range(len(key) - 1, 0, -1):
            if key[:n] == ("next",) or len(container[key[:n]].keys()) > 0:
                break
            del container[key[:n]]


class EncoderTransform(Transform):
    """Encode camera frames into features with a registered :class:`~encoders.base.Encoder`.

    Accepted frames, any leading batch dims: uint8 ``[..., H, W, 3]`` (0..255; other integer dtypes
    are read the same way), the env's ``("observation", "image", cam)``; float ``[..., 3, H, W]`` in
    [0, 1], what ``ToTensorImage()`` (then ``Resize``) makes of them; either dtype in the other layout.
    The shape decides the layout: one whose last and third-to-last dims are both 3, or neither, is a
    ``ValueError`` (in the spec check too), never a guess. Float frames are quantised to uint8
    (``x * 255`` rounded) before the encoder's preprocessing, which is exact for ``ToTensorImage``
    output of uint8 frames; values outside the range are clipped, with a warning the first time.

    Chained after torchrl's image transforms::

        env = TransformedEnv(make_env("reach_block", image_size=64), Compose(
            ToTensorImage(in_keys=[image_key()]), Resize(32, 32, in_keys=[image_key()]),
            EncoderTransform(encoder)))

    Args:
        encoder: from :func:`encoders.create_encoder`.
        in_keys: image keys (default ``("observation", "image", "wrist")``); add the ``("next", ...)``
            twins for offline data / replay buffers.
        out_keys: feature keys, one per in_key (default ``("observation", "feature", "wrist")``).
        del_keys: remove the image keys after encoding, from the TensorDict itself (as torchrl's
            transforms edit it in place) and from the observation spec.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from encoders import create_encoder, EncoderTransform
        >>> t = EncoderTransform(create_encoder("mae_vit_tiny", precision="fp32"), in_keys=["pixels"],
        ...                      out_keys=["vec"], del_keys=True)
        >>> td = TensorDict({"pixels": torch.zeros(4, 64, 64, 3, dtype=torch.uint8)}, [4])  # GymEnv layout
        >>> t(td) is td, td["vec"].shape, "pixels" in td.keys()
        (True, torch.Size([4, 192]), False)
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
        self._range_warned = False

    @property
    def embed_dim(self) -> int:
        """Feature size of the wrapped encoder."""
        return self.encoder.embed_dim

    @property
    def _deleted_keys(self) -> list:
        # An in_key reused as its out_key holds the features: never delete it.
        return [k for k in self.in_keys if k not in self.out_keys] if self.del_keys else []

    # ------------------------------------------------------------------ tensors
    def _as_encoder_input(self, images: torch.Tensor) -> torch.Tensor:
        """Any accepted frames -> uint8 ``[..., 3, H, W]``, what the encoder takes."""
        images, self._range_warned = encoder_input(images, warned=self._range_warned)
        return images

    def _apply_transform(self, images: torch.Tensor) -> torch.Tensor:
        return self.encoder(self._as_encoder_input(images))  # -> float32 [..., D]; no_grad inside when frozen

    # ------------------------------------------------------------------ TensorDicts
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict = super()._call(next_tensordict)  # writes out_keys into next_tensordict
        _delete(next_tensordict, self._deleted_keys)
        return next_tensordict

    @dispatch(source="in_keys", dest="out_keys")
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Encode a plain TensorDict / replay-buffer sample (any batch dims), in place.

        Args:
            tensordict: holds the ``in_keys``; gets the ``out_keys`` (and loses the ``in_keys`` with
                ``del_keys=True``). Returned as well.
        """
        tensordict = super().forward(tensordict)
        _delete(tensordict, self._deleted_keys)
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tolerant = self.missing_tolerance  # as torchrl's observation transforms: a reset may lack a key
        self.set_missing_tolerance(True)
        try:
            return self._call(tensordict_reset)
        finally:
            self.set_missing_tolerance(tolerant)

    # ------------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for ik, ok in zip(self.in_keys, self.out_keys):
            if observation_spec.get(ik, None) is None:
                continue
            s = observation_spec[ik]
            _channels_last(s.shape, s.dtype, f"the spec of {ik!r}")
            lead = s.shape[:-3]  # batch dims of the env
            observation_spec[ok] = Unbounded(shape=(*lead, *self.encoder.feature_shape), dtype=torch.float32,
                                             device=s.device)
        _delete(observation_spec, self._deleted_keys)
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(encoder={self.encoder.name}, embed_dim={self.embed_dim}, in_keys={self.in_keys}, "
                f"out_keys={self.out_keys}, del_keys={self.del_keys})")


class EncoderModule(TensorDictModule):
    """``TensorDictModule(encoder, in_keys=[image], out_keys=[feature])`` that reads the frames as
    :class:`EncoderTransform` does (uint8 ``[..., H, W, 3]``, float ``[..., 3, H, W]`` in [0, 1], ...):
    the encoder inside a policy (end to end, or a deployed frozen one). Its state dict is that of
    the plain ``TensorDictModule`` (``module.<encoder's keys>``).

    Example:
        >>> from tensordict import TensorDict
        >>> from encoders import create_encoder
        >>> m = EncoderModule(create_encoder("mae_vit_tiny", precision="fp32"), in_keys=[image_key()],
        ...                   out_keys=[feature_key()])
        >>> td = TensorDict({image_key(): torch.zeros(2, 64, 64, 3, dtype=torch.uint8)}, [2])
        >>> m(td)[feature_key()].shape
        torch.Size([2, 192])
    """

    def __init__(self, encoder, in_keys: Sequence, out_keys: Sequence):
        super().__init__(encoder, in_keys=_as_list(in_keys), out_keys=_as_list(out_keys))
        if len(self.in_keys) != 1 or len(self.out_keys) != 1:
            raise ValueError(f"EncoderModule reads one image key and writes one feature key, got in_keys={self.in_keys}, "
                             f"out_keys={self.out_keys}")
        self._range_warned = False

    def forward(self, tensordict: TensorDictBase, **kwargs) -> TensorDictBase:
        if kwargs:
            raise TypeError(f"EncoderModule takes a TensorDict only, got keyword arguments {sorted(kwargs)}")
        images, self._range_warned = encoder_input(tensordict.get(self.in_keys[0]), warned=self._range_warned)
        tensordict.set(self.out_keys[0], self.module(images))
        return tensordict
