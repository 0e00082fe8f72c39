"""controller.mvp_exact: the four things ir413/mvp's BC code does that ours does not by default,
each checked against MVP's arithmetic on a small hand-computed input.

Before the switch existed, policy.py claimed that ``normalize=false normalize_features=false`` gave
"the MVP code's raw-unit behaviour exactly"; it did not: the projections were initialised
orthogonally with zero biases, the gripper entered the loss unscaled, no static frame was dropped
(and actions were the commanded ones, not MVP's next-kept-state differences), and the encoder's
final LayerNorm, which MVP trains, was frozen inside the cached feature.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from mvp_tr.config import BCConfig, ControllerConfig
from mvp_tr.bc.train import mvp_frames, train_bc
from mvp_tr.core import keys
from mvp_tr.optim import param_groups
from mvp_tr.policy import MVPController, attach_final_norm, controller_of, make_policy


def _frames(states: list[list[float]], episode: int = 0) -> TensorDict:
    s = torch.tensor([row + [0.0] * (8 - len(row)) for row in states])
    n = len(states)
    return TensorDict({keys.STATE: s, keys.ACTION: torch.full((n, 8), 9.0),  # commanded actions: replaced
                       keys.EPISODE: torch.full((n,), episode, dtype=torch.int64), keys.STEP: torch.arange(n),
                       keys.feature_key(keys.DEFAULT_CAMERA): torch.arange(n, dtype=torch.float32)[:, None].repeat(1, 4)},
                      [n])


def test_static_frames_are_dropped_as_mvp_filter_demo_does():
    """MVP keeps step k when max |joint_k - joint_last_kept| > 0.004 or the gripper changed, then
    action = state[next kept] - state[kept]; the last kept step has no action. Hand-computed:
    episode 0, joint 0 creeps 0 -> 0.003 -> 0.006 (0.003 from its predecessor, but 0.006 from the
    last kept step: kept), then the gripper closes (kept), then a 0.002 twitch (dropped)."""
    ep0 = _frames([[0.0], [0.003], [0.006], [0.006, 0, 0, 0, 0, 0, 0, 1.0], [0.008, 0, 0, 0, 0, 0, 0, 1.0]])
    ep1 = _frames([[1.0], [1.5, 0.1]], episode=1)
    data = torch.cat([ep1, ep0])  # episodes in any order; steps sorted within each
    out = mvp_frames(data)
    assert out[keys.EPISODE].tolist() == [0, 0, 1] and out[keys.STEP].tolist() == [0, 2, 0]
    want = torch.zeros(3, 8)
    want[0, 0] = 0.006          # state[2] - state[0]: the dropped step's motion goes to the kept one before it
    want[1, 7] = 1.0            # state[3] - state[2]: the gripper closes (x 0.2 is the loss's, below)
    want[2, 0], want[2, 1] = 0.5, 0.1
    torch.testing.assert_close(out[keys.ACTION], want, rtol=0, atol=1e-7)
    feat = out[keys.feature_key(keys.DEFAULT_CAMERA)][:, 0].tolist()
    assert feat == [0.0, 2.0, 0.0]  # every other key follows its frame
    with pytest.raises(KeyError, match="mvp_exact drops static frames"):
        mvp_frames(data.exclude(keys.STEP))


def test_the_loss_is_mvps_mse_with_the_gripper_target_scaled_by_0_2():
    """One kept frame with action [0.01, 0 x 6, 1.0] (gripper closes). MVP's target is
    [0.01, 0 x 6, 0.2]; with the MLP's raw output forced to [0 x 7, 0.5] its MSE is
    (0.01^2 + 0.3^2) / 8 = 0.0112625. (Plain MSE on robot units, what ran before, gives
    (0.01^2 + 1.5^2) / 8 on the robot-unit output 2.5.)"""
    data = _frames([[0.0], [0.01, 0, 0, 0, 0, 0, 0, 1.0]])
    policy = make_policy(ControllerConfig(feature_dim=4, mvp_exact=True))
    c = controller_of(policy)
    last = [m for m in c.mlp.modules() if isinstance(m, nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0] * 7 + [0.5]))
    r = train_bc(policy, data, BCConfig(epochs=1, warmup_epochs=0, batch_size=8), progress=False)
    assert math.isclose(r.epoch_losses[0], (0.01 ** 2 + 0.3 ** 2) / 8, rel_tol=1e-5)
    with torch.no_grad():  # the module's output is in robot units: 5 x the raw gripper output
        last.weight.zero_()
        out = c(torch.zeros(1, 4), torch.zeros(1, 8))
    assert c.action_scale.tolist() == [1.0] * 7 + [5.0]
    assert out[0, 7].item() == pytest.approx(5 * last.bias[7].item(), rel=1e-6)


def test_projections_keep_pytorchs_default_init_and_only_the_mlp_is_orthogonal():
    """MVP's PixelActor.init_weights: orthogonal weights (gains sqrt 2, sqrt 2, sqrt 2, 0.01) on the
    actor MLP only; projections and every bias stay at nn.Linear's default."""
    torch.manual_seed(0)
    exact = MVPController(ControllerConfig(feature_dim=384, mvp_exact=True))
    torch.manual_seed(0)
    ours = MVPController(ControllerConfig(feature_dim=384))
    linears = [m for m in exact.mlp.modules() if isinstance(m, nn.Linear)]
    for m, gain in zip(linears, [math.sqrt(2)] * 3 + [0.01]):
        torch.testing.assert_close(m.weight @ m.weight.T, gain ** 2 * torch.eye(m.out_features), atol=1e-5, rtol=0)
        bound = 1 / math.sqrt(m.in_features)
        assert m.bias.abs().max() <= bound and m.bias.abs().sum() > 0  # nn.Linear's default bias
    for m in (exact.feature_proj, exact.state_proj):  # kaiming_uniform(a=sqrt 5): |w| <= 1 / sqrt(fan_in)
        bound = 1 / math.sqrt(m.in_features)
        assert m.weight.abs().max() <= bound and m.bias.abs().max() <= bound and m.bias.abs().sum() > 0
        gram = m.weight @ m.weight.T
        assert not torch.allclose(gram, gram[0, 0] * torch.eye(gram.shape[0]), atol=1e-3)  # not orthogonal
    p = ours.feature_proj.weight
    torch.testing.assert_close(p @ p.T, 2 * torch.eye(128), atol=1e-4, rtol=0)  # the default: orthogonal, zero bias
    assert ours.feature_proj.bias.abs().sum() == 0


def test_the_final_layernorm_trains_on_the_token_mvp_normalises():
    """MVP: feature = LayerNorm(x_cls) with the norm trainable. Ours caches y = LN0(x_cls) (the
    frozen encoder's norm); the controller recovers (y - b0) / w0 and applies its trainable copy,
    so after any update (w, b) it sees F.layer_norm(x_cls, w, b), as MVP does."""
    torch.manual_seed(1)
    d = 6
    w0, b0 = torch.rand(d) + 0.5, torch.randn(d)
    x = torch.randn(3, d) * 4 + 2                                  # pre-norm CLS tokens
    y = F.layer_norm(x, (d,), w0, b0, eps=1e-6)                    # what the feature cache holds
    c = MVPController(ControllerConfig(feature_dim=d, mvp_exact=True))
    assert not c.norm_weight.requires_grad                          # inert until a final norm is attached
    c.set_final_norm(w0, b0)
    assert c.norm_weight.requires_grad and c.norm_bias.requires_grad
    no_decay = param_groups(c, 0.01)[1]["params"]
    assert any(p is c.norm_weight for p in no_decay)                # MVP: no weight decay on norm parameters
    w, b = torch.rand(d) + 0.1, torch.randn(d)                      # a trained norm
    with torch.no_grad():
        c.norm_weight.copy_(w)
        c.norm_bias.copy_(b)
    seen = {}
    c.feature_proj.register_forward_hook(lambda m, i, o: seen.update(x=i[0]))  # returns None: output kept
    c(y, torch.zeros(3, 8))
    torch.testing.assert_close(seen["x"], F.layer_norm(x, (d,), w, b, eps=1e-6), atol=1e-5, rtol=1e-5)


def test_attach_final_norm_takes_a_frozen_vits_norm_and_nothing_else():
    from encoders import create_encoder

    vit = create_encoder("mae_vit_tiny", weights="random", precision="fp32")
    policy = make_policy(ControllerConfig(feature_dim=vit.embed_dim, mvp_exact=True))
    assert attach_final_norm(policy, vit)
    torch.testing.assert_close(controller_of(policy).norm0_weight, vit.backbone.vit.norm.weight.detach())
    assert not attach_final_norm(make_policy(ControllerConfig(feature_dim=vit.embed_dim)), vit)  # switch off
    conv = create_encoder("scratch_convnet", precision="fp32")        # trained end to end: its own layers
    e2e = make_policy(ControllerConfig(feature_dim=conv.embed_dim, mvp_exact=True), encoder=conv)
    assert not attach_final_norm(e2e, conv) and not controller_of(e2e).norm_weight.requires_grad


def test_mvp_exact_is_raw_units_on_the_arm_and_a_compare_key():
    from tests import ROOT

    cfg = ControllerConfig(feature_dim=4, mvp_exact=True)
    assert not cfg.normalize and not cfg.normalize_features
    with pytest.raises(ValueError, match="7 joints \\+ gripper"):
        ControllerConfig(feature_dim=4, state_dim=16, action_dim=16, mvp_exact=True)
    from hydra import compose, initialize_config_dir

    import recipes  # noqa: F401  (registers the recipes' schemas, which compare.yaml names first)

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base=None):
        controller = compose("compare", overrides=["controller.mvp_exact=true"]).controller
    assert controller.mvp_exact is True  # the switch exists in compare's config (its schema: ControllerConfig's), off by default
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base=None):
        assert compose("compare").controller.mvp_exact is False
