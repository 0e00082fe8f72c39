"""EncoderTransform against torchrl's transform test contract (TransformBase), on CPU.

The project's fake task (``mvp_tr.testing.FakeReachEnv``) emits uint8 ``[H, W, 3]`` frames at
("observation", "image", "wrist"), so these tests need no simulator; one test runs a real sim task
behind torchrl's ``ToTensorImage`` and ``Resize``.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import (Compose, ParallelEnv, RenameTransform, Resize, SerialEnv, ToTensorImage, TransformedEnv,
                          UnsqueezeTransform)
from torchrl.envs.utils import check_env_specs

from encoders import EncoderModule, EncoderTransform, create_encoder
from mvp_tr.core.keys import STATE, feature_key, image_key, next_key
from mvp_tr.testing import FakeReachEnv

IMG, FEAT = image_key("wrist"), feature_key("wrist")
H, W = 24, 32  # the env's frames are H x H; direct calls also use H x W


def ImageEnv():
    """The project's fake task (uint8 frames at ("observation", "image", "wrist"), an 8-d state), H px."""
    return FakeReachEnv(image_size=H, max_steps=4)


def _encoder(name="scratch_convnet", **kw):
    kw.setdefault("precision", "fp32")
    return create_encoder(name, **kw)


@pytest.fixture(scope="module")
def frozen():
    return _encoder("mae_vit_tiny")


def _make_transformed_env():
    return TransformedEnv(ImageEnv(), EncoderTransform(_encoder("mae_vit_tiny")))


def _images(*lead):
    """uint8 frames in the image key's layout, [..., H, W, 3]."""
    return torch.randint(0, 256, (*lead, H, W, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))


def _chw(frames):
    """The encoder's input layout, [..., 3, H, W], of [..., H, W, 3] frames."""
    return frames.movedim(-1, -3)


# ------------------------------------------------------------------ env contract
def test_single_trans_env_check(frozen):
    env = TransformedEnv(ImageEnv(), EncoderTransform(frozen))
    check_env_specs(env)
    spec = env.observation_spec[FEAT]
    assert isinstance(spec, Unbounded) and spec.shape == (192,) and spec.dtype == torch.float32
    reset = env.reset()
    assert reset[FEAT].shape == (192,)  # _reset encodes the first frame too
    torch.testing.assert_close(reset[FEAT], frozen(_chw(reset[IMG])), rtol=0, atol=1e-6)
    r = env.rollout(3)
    assert r[FEAT].shape == (3, 192) and r[next_key(FEAT)].shape == (3, 192)
    torch.testing.assert_close(r[next_key(FEAT)], frozen(_chw(r[next_key(IMG)])), rtol=0, atol=1e-6)


def test_serial_trans_env_check():
    env = SerialEnv(2, _make_transformed_env)
    check_env_specs(env)
    assert env.rollout(2)[FEAT].shape == (2, 2, 192)
    env.close()


def test_trans_serial_env_check(frozen):
    env = TransformedEnv(SerialEnv(2, ImageEnv), EncoderTransform(frozen, del_keys=True))
    check_env_specs(env)
    r = env.rollout(2)
    assert r[FEAT].shape == (2, 2, 192) and IMG not in r.keys(True)
    assert IMG not in env.observation_spec.keys(True)
    env.close()


@pytest.mark.slow
def test_parallel_trans_env_check():
    env = ParallelEnv(2, _make_transformed_env, mp_start_method="spawn")
    try:
        check_env_specs(env)
        assert env.rollout(2)[FEAT].shape == (2, 2, 192)
    finally:
        env.close()


@pytest.mark.slow
def test_trans_parallel_env_check(frozen):
    env = TransformedEnv(ParallelEnv(2, ImageEnv, mp_start_method="spawn"), EncoderTransform(frozen))
    try:
        check_env_specs(env)
        r = env.rollout(2)
        assert r[FEAT].shape == (2, 2, 192)
        torch.testing.assert_close(r[FEAT], frozen(_chw(r[IMG])), rtol=0, atol=1e-5)
    finally:
        env.close()


# ------------------------------------------------------------------ offline contract
def test_transform_no_env(frozen):
    t = EncoderTransform(frozen)
    td = TensorDict({IMG: _images(4)}, [4])
    out = t(td)
    assert out[FEAT].shape == (4, 192) and out[FEAT].dtype == torch.float32
    # bit for bit what the encoder gives on the stored channels-first frames (the feature cache's input)
    torch.testing.assert_close(out[FEAT], frozen(_chw(td[IMG]).contiguous()), rtol=0, atol=0)


def test_leading_batch_dims(frozen):
    t = EncoderTransform(frozen)
    imgs = _images(2, 5)
    out = t(TensorDict({IMG: imgs}, [2, 5]))[FEAT]  # [2, 5, H, W, 3] -> [2, 5, D]
    assert out.shape == (2, 5, 192)
    flat = frozen(_chw(imgs.reshape(10, H, W, 3)))
    torch.testing.assert_close(out.reshape(10, 192), flat, rtol=0, atol=1e-6)


def test_transform_compose(frozen):
    t = Compose(EncoderTransform(frozen), UnsqueezeTransform(dim=-2, in_keys=[FEAT], out_keys=[("obs", "feat_u")]))
    out = t(TensorDict({IMG: _images(3)}, [3]))
    assert out["obs", "feat_u"].shape == (3, 1, 192)
    env = TransformedEnv(ImageEnv(), t.clone())
    check_env_specs(env)
    assert env.rollout(2)["obs", "feat_u"].shape == (2, 1, 192)


def test_transform_rb(frozen):
    t = EncoderTransform(frozen, in_keys=[IMG, next_key(IMG)], out_keys=[FEAT, next_key(FEAT)])
    rb = ReplayBuffer(storage=LazyTensorStorage(16), transform=t, batch_size=5)
    data = TensorDict({IMG: _images(10)}, [10])
    data[next_key(IMG)] = _images(10).flip(0)
    rb.extend(data)
    s = rb.sample()
    assert s[FEAT].shape == (5, 192) and s[next_key(FEAT)].shape == (5, 192)
    torch.testing.assert_close(s[FEAT], frozen(_chw(s[IMG])), rtol=0, atol=1e-6)
    assert FEAT not in rb.storage[torch.arange(10)].keys(True)  # the stored data is never modified


def test_transform_inverse(frozen):
    t = EncoderTransform(frozen)
    td = TensorDict({IMG: _images(2), "action": torch.ones(2, 8)}, [2])
    back = t.inv(td.clone())
    assert set(back.keys(True)) == set(td.keys(True))
    torch.testing.assert_close(back["action"], td["action"])
    env = TransformedEnv(ImageEnv(), EncoderTransform(frozen))
    assert env.action_spec.shape == (8,)  # no inverse keys: action spec untouched


def test_transform_model_frozen_feeds_trainable_policy(frozen):
    t = EncoderTransform(frozen)
    head = TensorDictModule(torch.nn.Linear(192, 8), in_keys=[FEAT], out_keys=["action"])
    model = torch.nn.Sequential(t, head)
    model.train()
    assert not frozen.training and t.encoder.training is False  # frozen stays in eval through .train()
    out = model(TensorDict({IMG: _images(3)}, [3]))
    assert not out[FEAT].requires_grad  # computed under no_grad, but not an inference tensor:
    out["action"].pow(2).sum().backward()  # a trainable head can backprop from it
    assert head.module.weight.grad is not None and head.module.weight.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in frozen.parameters())


def test_transform_trainable_scratch_gets_gradients():
    enc = _encoder("scratch_convnet")
    t = EncoderTransform(enc)
    t.train()
    assert enc.training
    out = t(TensorDict({IMG: _images(4)}, [4]))[FEAT]
    assert out.shape == (4, 256) and out.requires_grad
    out.pow(2).mean().backward()
    grads = [p.grad for p in enc.parameters()]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0
    t.eval()
    assert not enc.training


def test_transform_bad_arguments(frozen):
    with pytest.raises(ValueError, match="out_key"):
        EncoderTransform(frozen, in_keys=[IMG, next_key(IMG)], out_keys=[FEAT])
    with pytest.raises(ValueError, match="create_encoder"):
        EncoderTransform(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="uint8"):
        EncoderTransform(frozen)(TensorDict({IMG: torch.ones(2, H, W, 3, dtype=torch.bool)}, [2]))
    with pytest.raises(ValueError, match=r"RGB frames"):
        EncoderTransform(frozen)(TensorDict({IMG: torch.zeros(2, 4, H, W, dtype=torch.uint8)}, [2]))


def test_transform_float_frames(frozen):
    """Float frames [3, H, W] in [0, 1] (torchrl's ToTensorImage output) give the features of the uint8 frames."""
    imgs = _images(3)
    out = EncoderTransform(frozen)(TensorDict({IMG: _chw(imgs).float() / 255}, [3]))[FEAT]
    torch.testing.assert_close(out, frozen(_chw(imgs)), rtol=0, atol=0)


def test_transform_del_keys_in_place(frozen):
    """del_keys=True edits the given TensorDict, as torchrl's transforms do, and drops the emptied image group."""
    td = TensorDict({IMG: _images(2), STATE: torch.zeros(2, 8)}, [2])
    out = EncoderTransform(frozen, del_keys=True)(td)
    assert out is td
    assert set(td.keys(True)) == {"observation", STATE, ("observation", "feature"), FEAT}
    torch.testing.assert_close(td[FEAT], frozen(_chw(_images(2))), rtol=0, atol=0)
    two = TensorDict({image_key("wrist"): _images(2), image_key("table"): _images(2)}, [2])
    EncoderTransform(frozen, del_keys=True)(two)  # the other camera keeps its group
    assert image_key("table") in two.keys(True) and IMG not in two.keys(True)


# ------------------------------------------------------------------ torchrl's image chain on a sim task
def test_sim_env_behind_to_tensor_image_and_resize(frozen):
    """make_env's uint8 [H, W, 3] frames -> ToTensorImage -> Resize -> EncoderTransform: the specs check,
    the shapes are torchrl's, and the features equal the encoder on the raw frames resized the same way."""
    from tasks import make_env

    size, side = 32, 48
    raw = ("raw", "wrist")
    env = TransformedEnv(make_env("reach_block", image_size=size, seed=0), Compose(
        RenameTransform([IMG], [raw], create_copy=True),  # the untouched uint8 frames, for the reference
        ToTensorImage(in_keys=[IMG]), Resize(side, side, in_keys=[IMG]), EncoderTransform(frozen)))
    check_env_specs(env)
    spec = env.observation_spec
    assert spec[IMG].shape == (3, side, side) and spec[IMG].dtype == torch.float32
    assert spec[raw].shape == (size, size, 3) and spec[raw].dtype == torch.uint8 and spec[FEAT].shape == (192,)
    r = env.rollout(3)
    assert r[raw].shape == (3, size, size, 3) and r[IMG].shape == (3, 3, side, side) and r[FEAT].shape == (3, 192)
    assert float(r[IMG].min()) >= 0 and float(r[IMG].max()) <= 1
    frames = torch.cat([r[raw], r[next_key(raw)][-1:]])  # [4, size, size, 3]
    resized = Resize(side, side, in_keys=["x"])(TensorDict(x=_chw(frames).float() / 255, batch_size=[4]))["x"]
    want = EncoderTransform(frozen, in_keys=["x"], out_keys=["f"])(TensorDict(x=resized, batch_size=[4]))["f"]
    torch.testing.assert_close(r[FEAT], want[:-1], rtol=0, atol=1e-5)
    torch.testing.assert_close(r[next_key(FEAT)], want[1:], rtol=0, atol=1e-5)
    same = EncoderTransform(frozen)(TensorDict({IMG: frames}, [4]))[FEAT]  # the raw HWC frames, no resize
    torch.testing.assert_close(same, frozen(_chw(frames)), rtol=0, atol=0)
    assert not torch.allclose(same, want, atol=1e-3)  # the resize is part of what was compared above
    env.close()


def test_channels_first_uint8_through_to_tensor_image_is_refused(frozen):
    """The bug this layout fixes: channels-first uint8 through ToTensorImage is [W, 3, H]; refused by name."""
    bad = ToTensorImage(in_keys=[IMG])(TensorDict({IMG: _chw(_images(2))}, [2]))
    assert bad[IMG].shape == (2, W, 3, H)  # [3, H, W] read as [H, W, 3] and moved to the front
    with pytest.raises(ValueError, match="ToTensorImage was given channels-first frames"):
        EncoderTransform(frozen)(bad)
    with pytest.raises(ValueError, match="ambiguous"):
        EncoderTransform(frozen)(TensorDict({IMG: torch.zeros(2, 3, 8, 3, dtype=torch.uint8)}, [2]))


def test_encoder_module_reads_the_key_layout_and_keeps_the_plain_state_dict(frozen):
    """EncoderModule (the encoder inside a policy) takes the HWC key, gives the encoder's features of the
    channels-first frames, and its state dict is the plain TensorDictModule's, so saved policies load."""
    m = EncoderModule(frozen, in_keys=[IMG], out_keys=[FEAT])
    plain = TensorDictModule(frozen, in_keys=[IMG], out_keys=[FEAT])
    assert list(m.state_dict()) == list(plain.state_dict()) and list(m.state_dict())[0].startswith("module.")
    imgs = _images(3)
    out = m(TensorDict({IMG: imgs}, [3]))[FEAT]
    torch.testing.assert_close(out, plain(TensorDict({IMG: _chw(imgs).contiguous()}, [3]))[FEAT], rtol=0, atol=0)
    floats = m(TensorDict({IMG: _chw(imgs).float() / 255}, [3]))[FEAT]  # behind ToTensorImage
    torch.testing.assert_close(floats, out, rtol=0, atol=0)
    with pytest.raises(ValueError, match="neither|no dim of 3"):
        m(TensorDict({IMG: torch.zeros(3, 8, 8, 4, dtype=torch.uint8)}, [3]))
    with pytest.raises(ValueError, match="one image key"):
        EncoderModule(frozen, in_keys=[IMG, next_key(IMG)], out_keys=[FEAT, next_key(FEAT)])
