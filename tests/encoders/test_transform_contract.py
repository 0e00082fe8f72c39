"""EncoderTransform on torchrl's pixel conventions, under torchrl's ``TransformBase`` test contract.

The contract checks torchrl applies to ``R3MTransform`` (single / serial / parallel env checks,
no-env, Compose, env, model, replay buffer, inverse), here on CPU and on torchrl's own pixel mock
envs (``torchrl.testing.mocking_classes``, shipped with the wheel: float ``[7, 7, 3]`` pixels), on
a GymEnv-style env of uint8 ``[H, W, 3]`` frames, and on the same behind torchrl's
``ToTensorImage`` (float ``[3, H, W]`` in [0, 1]); then under torchrl's ``Collector`` over a project
env (uint8 ``[H, W, 3]`` at its image key). Features are compared with the encoder run on the same
frames as uint8 ``[..., 3, H, W]``.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import (Bounded, Categorical, Composite, LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer,
                          Unbounded)
from torchrl.envs import (Compose, EnvBase, ParallelEnv, RenameTransform, SerialEnv, ToTensorImage,
                          TransformedEnv)
from torchrl.envs.utils import check_env_specs
from torchrl.testing.mocking_classes import (ContinuousActionConvMockEnvNumpy, DiscreteActionConvMockEnv,
                                             DiscreteActionConvMockEnvNumpy)

from encoders import EncoderTransform, create_encoder
from mvp_tr.core.keys import feature_key, image_key, next_key

ENCODER = "mae_vit_tiny_112"  # frozen, D = 192, smallest input of the zoo's ViTs
D = 192
H, W = 32, 40
CLIPPED = pytest.mark.filterwarnings("ignore:EncoderTransform.*clipped:UserWarning")  # torchrl mocks: floats > 1


class GymPixelsEnv(EnvBase):
    """Pixels as ``GymEnv(from_pixels=True, pixels_only=True)`` emits them: uint8 ``[H, W, 3]`` at ``"pixels"``."""

    def __init__(self, max_steps: int = 3, seed: int = 0):
        super().__init__(batch_size=torch.Size([]))
        self.observation_spec = Composite(pixels=Bounded(0, 255, (H, W, 3), dtype=torch.uint8))
        self.action_spec = Bounded(-1.0, 1.0, (2,))
        self.reward_spec = Unbounded((1,))
        self.full_done_spec = Composite(done=Categorical(2, (1,), dtype=torch.bool),
                                        terminated=Categorical(2, (1,), dtype=torch.bool))
        self.max_steps, self.steps = max_steps, 0
        self._set_seed(seed)

    def _frame(self, done: bool) -> TensorDict:
        td = TensorDict(done=torch.tensor([done]), terminated=torch.tensor([done]))
        td["pixels"] = torch.randint(0, 256, (H, W, 3), dtype=torch.uint8, generator=self.rng)
        return td

    def _reset(self, tensordict=None, **kwargs):
        self.steps = 0
        return self._frame(False)

    def _step(self, tensordict):
        self.steps += 1
        td = self._frame(self.steps >= self.max_steps)
        td["reward"] = torch.zeros(1)
        return td

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(int(seed or 0))
        return seed


def _tensor_image_env():
    """The same frames as float [3, H, W] in [0, 1], as torchrl's ToTensorImage leaves them."""
    return TransformedEnv(GymPixelsEnv(), ToTensorImage(in_keys=["pixels"]))


SOURCES = {"torchrl_mock_discrete": DiscreteActionConvMockEnvNumpy, "torchrl_mock_continuous": ContinuousActionConvMockEnvNumpy,
           "uint8_hwc": GymPixelsEnv, "float_chw": _tensor_image_env}


def _transform(encoder=None, del_keys=True):
    encoder = create_encoder(ENCODER, precision="fp32") if encoder is None else encoder
    return EncoderTransform(encoder, in_keys=["pixels"], out_keys=["vec"], del_keys=del_keys)


def _mock_env_transformed():
    return TransformedEnv(DiscreteActionConvMockEnvNumpy(), _transform())  # module level: spawn workers import it


def _uint8_chw(pixels: torch.Tensor) -> torch.Tensor:
    """Reference conversion of any test frame to what the encoder takes: uint8 [..., 3, H, W]."""
    if pixels.shape[-1] == 3:
        pixels = pixels.movedim(-1, -3)
    if pixels.is_floating_point():
        pixels = (pixels.clamp(0, 1) * 255).round()
    return pixels.to(torch.uint8)


@pytest.fixture(scope="module")
def enc():
    return create_encoder(ENCODER, precision="fp32")


# ------------------------------------------------------------------ env checks
@CLIPPED
@pytest.mark.parametrize("source", list(SOURCES))
@pytest.mark.parametrize("del_keys", [True, False], ids=["del_keys", "keep_keys"])
def test_single_trans_env_check(enc, source, del_keys):
    env = SOURCES[source]().append_transform(_transform(enc, del_keys))
    check_env_specs(env)
    spec = env.observation_spec["vec"]
    assert isinstance(spec, Unbounded) and spec.shape == (D,) and spec.dtype == torch.float32
    assert ("pixels" in env.observation_spec.keys()) is not del_keys
    r = env.rollout(3)
    assert r["vec"].shape == (3, D) and r["next", "vec"].shape == (3, D)
    assert ("pixels" in r.keys()) is not del_keys and (("next", "pixels") in r.keys(True)) is not del_keys
    if not del_keys:
        torch.testing.assert_close(r["next", "vec"], enc(_uint8_chw(r["next", "pixels"])), rtol=0, atol=1e-5)


def test_uint8_hwc_env_matches_chw_frames(enc):
    """The GymEnv layout, its ToTensorImage float twin and the project layout give the same features."""
    r_u8 = TransformedEnv(GymPixelsEnv(), _transform(enc, del_keys=False)).rollout(3)
    r_f = _tensor_image_env().append_transform(_transform(enc, del_keys=False)).rollout(3)
    assert r_f["pixels"].dtype == torch.float32 and r_f["pixels"].shape == (3, 3, H, W)
    ref = enc(r_u8["next", "pixels"].permute(0, 3, 1, 2).contiguous())
    torch.testing.assert_close(r_u8["next", "vec"], ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(r_f["next", "vec"], ref, rtol=0, atol=1e-5)  # float frames quantise back exactly


@CLIPPED
def test_serial_trans_env_check(enc):
    env = SerialEnv(2, _mock_env_transformed)
    check_env_specs(env)
    r = env.rollout(2)
    assert r["vec"].shape == (2, 2, D) and "pixels" not in r.keys()
    torch.testing.assert_close(r["next", "vec"], enc(_uint8_chw(r["next", "pixels_orig"])), rtol=0, atol=1e-5)
    env.close()


@pytest.mark.slow
def test_parallel_trans_env_check(enc):
    _check_two_env_batch(ParallelEnv(2, _mock_env_transformed, mp_start_method="spawn"), enc)


def _check_two_env_batch(env, enc):
    """specs, the image key gone, and (the workers' encoders come from the same seed) the features of here."""
    try:
        check_env_specs(env)
        r = env.rollout(2)
        assert r["vec"].shape == (2, 2, D) and "pixels" not in r.keys()
        torch.testing.assert_close(r["next", "vec"], enc(_uint8_chw(r["next", "pixels_orig"])), rtol=0, atol=1e-5)
    finally:
        env.close()


def test_trans_serial_env_check(enc):
    env = TransformedEnv(SerialEnv(2, GymPixelsEnv), _transform(enc))
    check_env_specs(env)
    r = env.rollout(2)
    assert r["vec"].shape == (2, 2, D) and "pixels" not in r.keys() and "pixels" not in env.observation_spec.keys()
    env.close()


@CLIPPED
@pytest.mark.slow
def test_trans_parallel_env_check(enc):
    _check_two_env_batch(TransformedEnv(ParallelEnv(2, DiscreteActionConvMockEnvNumpy, mp_start_method="spawn"),
                                        _transform(enc)), enc)


@CLIPPED
def test_transform_env(enc):
    """reset and step each carry the features and, with del_keys, no pixels (R3M's key sets)."""
    env = TransformedEnv(DiscreteActionConvMockEnvNumpy(), _transform(enc))
    td = env.reset()
    keys = {"vec", "done", "pixels_orig", "terminated"}
    assert set(td.keys()) == keys
    torch.testing.assert_close(td["vec"], enc(_uint8_chw(td["pixels_orig"])), rtol=0, atol=1e-5)
    td = env.rand_step(td)
    keys |= {"action", "next", ("next", "vec"), ("next", "pixels_orig"), ("next", "reward"), ("next", "done"),
             ("next", "terminated")}
    assert set(td.keys(True)) == keys
    obs_keys = list(env.observation_spec.keys())
    expected = set(env.state_spec.keys()) | set(obs_keys) | {("next", k) for k in obs_keys} | {
        "action", ("next", "reward"), ("next", "done"), ("next", "terminated"), "terminated", "done", "next"}
    assert set(env.rollout(3).keys(True)) == expected


def test_transform_env_warns_once_on_out_of_range_floats(enc):
    t = _transform(enc)
    with pytest.warns(UserWarning, match="clipped"):
        TransformedEnv(DiscreteActionConvMockEnvNumpy(), t).rollout(2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t(TensorDict(pixels=torch.full((7, 7, 3), 2.0)))  # the second time: silent


# ------------------------------------------------------------------ offline checks
FRAMES = {  # name -> [2, H, W, 3] / [2, 3, H, W] frames of one uint8 batch in each accepted convention
    "uint8_chw": lambda u: u,
    "uint8_hwc": lambda u: u.permute(0, 2, 3, 1),
    "int64_hwc": lambda u: u.permute(0, 2, 3, 1).long(),  # torch.randint's default dtype, as R3M's tests feed
    "float_chw": lambda u: u.float() / 255,
    "float_hwc": lambda u: u.permute(0, 2, 3, 1).float() / 255,
}


def _u8(*lead, seed=1):
    return torch.randint(0, 256, (*lead, 3, H, W), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("layout", list(FRAMES))
def test_transform_no_env(enc, layout):
    u8 = _u8(2)
    td = TensorDict(pixels=FRAMES[layout](u8), batch_size=[2])
    out = _transform(enc)(td)
    assert out is td and "pixels" not in td.keys()  # edited in place
    assert td["vec"].shape == (2, D) and td["vec"].dtype == torch.float32
    torch.testing.assert_close(td["vec"], enc(u8), rtol=0, atol=1e-5)
    unbatched = TensorDict(pixels=FRAMES[layout](u8)[0])  # R3M's no-env case: batch [], one frame
    _transform(enc)(unbatched)
    torch.testing.assert_close(unbatched["vec"], td["vec"][0], rtol=0, atol=1e-5)


def test_transform_no_env_keeps_keys_without_del_keys(enc):
    td = TensorDict(pixels=FRAMES["uint8_hwc"](_u8(2)), batch_size=[2])
    assert _transform(enc, del_keys=False)(td) is td and {"pixels", "vec"} <= set(td.keys())


def test_transform_compose(enc):
    u8 = _u8(2)
    td = TensorDict(pixels=FRAMES["uint8_hwc"](u8), batch_size=[2])
    Compose(_transform(enc))(td)
    assert "pixels" not in td.keys() and td["vec"].shape == (2, D)
    torch.testing.assert_close(td["vec"], enc(u8), rtol=0, atol=1e-5)
    td2 = TensorDict(pixels=FRAMES["uint8_hwc"](u8), batch_size=[2])  # behind torchrl's own image transform
    Compose(ToTensorImage(in_keys=["pixels"]), _transform(enc))(td2)
    assert set(td2.keys()) == {"vec"}
    torch.testing.assert_close(td2["vec"], td["vec"], rtol=0, atol=1e-5)


def test_transform_model(enc):
    u8 = _u8(10)
    module = nn.Sequential(_transform(enc), nn.Identity())
    sample = module(TensorDict(pixels=FRAMES["int64_hwc"](u8), batch_size=[10]))
    assert "vec" in sample.keys() and "pixels" not in sample.keys()
    torch.testing.assert_close(sample["vec"], enc(u8), rtol=0, atol=1e-5)


@pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
def test_transform_rb(enc, rbclass):
    u8 = _u8(10)
    rb = rbclass(storage=LazyTensorStorage(20))
    rb.append_transform(_transform(enc))
    rb.extend(TensorDict(pixels=FRAMES["uint8_hwc"](u8), batch_size=[10]))
    sample = rb.sample(10)
    assert "vec" in sample.keys() and "pixels" not in sample.keys() and sample["vec"].shape == (10, D)
    assert "pixels" in rb.storage[torch.arange(10)].keys()  # the stored frames are left alone
    ref = enc(u8)
    assert torch.cdist(sample["vec"], ref).min(1).values.max() < 1e-4  # each row is one stored frame's features


def test_transform_inverse(enc):
    """No inverse: inv() passes data through and the action spec is untouched."""
    t = _transform(enc)
    td = TensorDict(pixels=FRAMES["uint8_hwc"](_u8(2)), action=torch.ones(2, 2), batch_size=[2])
    back = t.inv(td)
    assert set(back.keys()) == {"pixels", "action"}
    torch.testing.assert_close(back["pixels"], td["pixels"])
    base = GymPixelsEnv()
    assert TransformedEnv(GymPixelsEnv(), _transform(enc)).full_action_spec == base.full_action_spec


def test_transform_spec_rejects_non_rgb(enc):
    with pytest.raises(ValueError, match=r"RGB frames \[\.\.\., 3, H, W\] or \[\.\.\., H, W, 3\]"):
        _transform(enc)(TensorDict(pixels=torch.zeros(2, 1, 7, 7)))
    with pytest.raises(ValueError, match="'pixels'"):  # torchrl's grayscale mock: fails at spec time, naming the key
        TransformedEnv(DiscreteActionConvMockEnv(), _transform(enc)).observation_spec


def test_spec_refuses_channels_first_uint8_behind_to_tensor_image(enc):
    """The issue's case: a channels-first uint8 env behind ToTensorImage has [W, 3, H] specs; refused at spec time."""
    class ChannelsFirst(GymPixelsEnv):
        def __init__(self):
            super().__init__()
            self.observation_spec = Composite(pixels=Bounded(0, 255, (3, H, W), dtype=torch.uint8))

        def _frame(self, done):
            td = super()._frame(done)
            td["pixels"] = td["pixels"].permute(2, 0, 1).contiguous()
            return td

    env = TransformedEnv(ChannelsFirst(), ToTensorImage(in_keys=["pixels"]))
    assert env.observation_spec["pixels"].shape == (W, 3, H)
    with pytest.raises(ValueError, match=r"the spec of 'pixels' .*ToTensorImage was given channels-first frames"):
        env.append_transform(_transform(enc)).observation_spec
    ok = TransformedEnv(GymPixelsEnv(), ToTensorImage(in_keys=["pixels"])).append_transform(_transform(enc))
    assert ok.observation_spec["vec"].shape == (D,)  # the same chain on torchrl's [H, W, 3]


# ------------------------------------------------------------------ a project env under torchrl's Collector
def test_collector_project_env(enc):
    from tasks import make_env

    img, feat, copy = image_key("wrist"), feature_key("wrist"), ("reference", "wrist")
    env = TransformedEnv(make_env("reach_block", image_size=64, seed=0),
                         Compose(RenameTransform([img], [copy], create_copy=True),  # kept to check the features
                                 EncoderTransform(enc, del_keys=True)))
    collector = Collector(env, None, frames_per_batch=4, total_frames=8)  # random policy from the action spec
    try:
        batches = list(collector)
    finally:
        collector.shutdown()
    assert len(batches) == 2
    for b in batches:
        assert b.batch_size == (4,) and b[feat].shape == (4, D) and b[next_key(feat)].shape == (4, D)
        assert not any("image" in k for k in b.keys(True, True) if isinstance(k, tuple))
        torch.testing.assert_close(b[feat], enc(_uint8_chw(b[copy])), rtol=0, atol=1e-5)
        torch.testing.assert_close(b[next_key(feat)], enc(_uint8_chw(b[next_key(copy)])), rtol=0, atol=1e-5)
    assert not torch.equal(batches[0][feat], batches[1][feat])  # the frames (and features) move on
