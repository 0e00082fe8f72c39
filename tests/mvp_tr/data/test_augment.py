"""BC augmentation: the pixel primitives, K cached copies drawn per sample, on-the-fly pixels end to
end, joint noise on the proprio input, and the checks on bad settings."""

from __future__ import annotations

import pytest
import torch
from mvp_tr.config import AugmentConfig, BCConfig, ControllerConfig
from mvp_tr.bc.train import train_bc
from mvp_tr.core import keys
from mvp_tr.data.augment import augment_images
from mvp_tr.policy import make_policy

FK, IK = keys.feature_key("wrist"), keys.image_key("wrist")


def _frames(n=4, size=16, seed=0):
    return torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def test_each_primitive_does_what_it_says():
    x = _frames()
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    assert torch.equal(augment_images(x, AugmentConfig(), g()), x)                       # all off: untouched
    grey = augment_images(x, AugmentConfig(grayscale=1.0), g())
    assert torch.equal(grey[:, 0], grey[:, 1]) and torch.equal(grey[:, 1], grey[:, 2])
    shifted = augment_images(x, AugmentConfig(shift=3), g())
    assert shifted.shape == x.shape and shifted.dtype == torch.uint8 and not torch.equal(shifted, x)
    # a shift moves content: some offset of the padded original matches each shifted frame exactly
    from torchvision.transforms.v2 import functional as F
    padded = F.pad(x[0], [3, 3, 3, 3], padding_mode="edge")
    assert any(torch.equal(padded[:, dy:dy + 16, dx:dx + 16], shifted[0]) for dy in range(7) for dx in range(7))
    blurred = augment_images(x, AugmentConfig(blur=1.0), g())
    assert blurred.float().std() < x.float().std()                                       # smoother
    jit = augment_images(x, AugmentConfig(color_jitter=0.4), g())
    assert not torch.equal(jit, x)
    assert torch.equal(jit, augment_images(x, AugmentConfig(color_jitter=0.4), g()))     # same generator, same draw
    per_frame = augment_images(x[:1].expand(4, -1, -1, -1).contiguous(), AugmentConfig(shift=3), g())
    assert len({bytes(f.numpy()) for f in per_frame}) > 1                                # each frame its own draw


@pytest.mark.parametrize("bad, message", [({"copies": 0}, "copies"), ({"shift": -1}, "shift"),
                                          ({"blur": 1.5}, "probability"), ({"joint_noise": -0.1}, "std"),
                                          ({"color_jitter": 1.0}, "color_jitter")])
def test_bad_settings_are_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        AugmentConfig(**bad)
    with pytest.raises(ValueError, match="uint8"):
        augment_images(torch.zeros(1, 3, 8, 8), AugmentConfig(shift=1))


def _spy(policy) -> list:
    """The (feature, state) inputs the controller is called with, recorded by a forward pre-hook."""
    from mvp_tr.policy import controller_of

    seen = []
    controller_of(policy).register_forward_pre_hook(lambda m, args: seen.append([a.detach().clone() for a in args]))
    return seen


def _data(n=32, k=None, d=6):
    shape = (n, k, d) if k else (n, d)
    return __import__("tensordict").TensorDict({FK: torch.randn(*shape), keys.STATE: torch.randn(n, 8),
                                                keys.ACTION: 0.01 * torch.randn(n, 8)}, [n])


def test_each_sample_draws_one_of_the_cached_copies_and_joint_noise_moves_the_state():
    data = _data(k=3)
    policy = make_policy(ControllerConfig(feature_dim=6, normalize_features=False, normalize=False))
    seen = _spy(policy)
    train_bc(policy, data, BCConfig(epochs=3, batch_size=32, warmup_epochs=0), progress=False,
             augment=AugmentConfig(copies=3, shift=1, joint_noise=0.05))
    feats = torch.cat([s[0] for s in seen[:3]])            # [96, 6]: three epochs' batches
    stored = data[FK]                                          # [32, 3, 6]
    hit = (feats[:, None, None, :] == stored[None]).all(-1)    # which (frame, copy) each input is
    assert bool(hit.any(-1).any(-1).all())                     # every input is one of the cached copies
    assert len(set(hit.nonzero()[:, 2].tolist())) == 3         # and all three copies are drawn
    states = torch.cat([s[1] for s in seen[:3]])
    assert not (states[:, None, :] == data[keys.STATE][None]).all(-1).any()   # noise on every state input


def test_pixel_augmentation_on_fixed_features_needs_the_copies():
    policy = make_policy(ControllerConfig(feature_dim=6))
    with pytest.raises(ValueError, match="augment.copies=4 cached copies"):
        train_bc(policy, _data(), BCConfig(epochs=1, warmup_epochs=0), progress=False, augment=AugmentConfig(shift=2))


def test_end_to_end_frames_are_augmented_per_batch():
    from mvp_tr.testing import FakeEncoder

    class Trainable(FakeEncoder):
        trainable = True

        def __init__(self):
            super().__init__(embed_dim=6)
            self.requires_grad_(True)
            self.inputs = []

        def forward(self, images):
            self.inputs.append(images.detach().clone())
            return super().forward(images)

    enc = Trainable()
    n = 16
    data = __import__("tensordict").TensorDict({IK: _frames(n).permute(0, 2, 3, 1), keys.STATE: torch.randn(n, 8),
                                                keys.ACTION: 0.01 * torch.randn(n, 8)}, [n])
    policy = make_policy(ControllerConfig(feature_dim=6), encoder=enc)
    train_bc(policy, data, BCConfig(epochs=2, batch_size=16, warmup_epochs=0), progress=False,
             augment=AugmentConfig(grayscale=1.0))
    seen = torch.cat(enc.inputs[:2])
    assert seen.shape[1:] == (3, 16, 16)                        # the key's [B,H,W,3] reached the encoder as [B,3,H,W]
    assert torch.equal(seen[:, 0], seen[:, 1])                  # every training frame went grey
    assert not torch.equal(data[IK][..., 0], data[IK][..., 1])  # the stored frames did not
