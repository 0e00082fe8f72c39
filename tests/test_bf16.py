"""bf16 inference path of frozen encoders: prepacked oneDNN Linears (encoders._bf16) and the per-entry modes."""

from __future__ import annotations

import pytest
import timm
import torch
import torch.nn as nn
import torch.nn.functional as F

import encoders._bf16 as bf16
from encoders import create_encoder
from encoders._bf16 import BF16Linear, convert_linears


@pytest.fixture(autouse=True)
def _offline(tmp_path, monkeypatch):
    monkeypatch.setenv("MVP_TR_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


def _lin(i=32, o=24, seed=0, bias=True):
    torch.manual_seed(seed)
    return nn.Linear(i, o, bias=bias)


def _ref(lin, x, act="none"):
    """The same layer computed with plain bf16 ops (weights rounded to bf16 as BF16Linear holds them)."""
    b = None if lin.bias is None else lin.bias.detach().bfloat16()
    y = F.linear(x.bfloat16(), lin.weight.detach().bfloat16(), b).float()
    return F.gelu(y) if act == "gelu" else y


def _rel(a, b):
    return float((a.float() - b.float()).norm() / b.float().norm())


@pytest.mark.parametrize("packed", [True, False], ids=["onednn", "fallback"])
@pytest.mark.parametrize("act", ["none", "gelu"])
@pytest.mark.parametrize("bias", [True, False])
def test_bf16_linear_matches_plain_bf16_linear(monkeypatch, packed, act, bias):
    if packed and not bf16.onednn_linear_available():
        pytest.skip("this torch build has no oneDNN bf16 linear (mkldnn._linear_pointwise); runs on x86 "
                    "CPU builds of torch with mkldnn enabled (torch.backends.mkldnn.is_available())")
    if not packed:
        monkeypatch.setattr(bf16, "onednn_linear_available", lambda: False)
    lin = _lin(bias=bias)
    layer = BF16Linear(lin, act)
    with torch.no_grad():
        for shape in [(3, 32), (2, 50, 32), (1, 7, 9, 32)]:  # packed on the first call (3 rows), reused for others
            x = torch.randn(*shape)
            y = layer(x)
            assert y.dtype == torch.bfloat16 and y.shape == (*shape[:-1], 24)
            assert _rel(y, _ref(lin, x, act)) < 1e-2
    if packed:
        assert layer._packed is not None


def test_bf16_linear_repacks_after_load_state_dict():
    layer = BF16Linear(_lin(seed=0))
    x = torch.randn(5, 32)
    with torch.no_grad():
        before = layer(x)
        other = _lin(seed=1)
        layer.load_state_dict(other.state_dict())  # same keys and shapes as nn.Linear
        after = layer(x)
    assert layer.weight.dtype == torch.bfloat16 and not layer.weight.requires_grad
    assert _rel(after, _ref(other, x)) < 1e-2 and _rel(after, before) > 0.1


def test_bf16_linear_with_grad_enabled_uses_the_differentiable_path():
    lin = _lin()
    layer = BF16Linear(lin, "gelu")
    x = torch.randn(4, 32, requires_grad=True)
    layer(x).float().sum().backward()  # oneDNN's kernel has no autograd: F.linear is used
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_bf16_linear_rejects_unknown_activation():
    with pytest.raises(ValueError, match="act"):
        BF16Linear(_lin(), "relu")


def test_convert_linears_on_a_timm_vit_fuses_gelu_and_keeps_the_state_dict():
    torch.manual_seed(0)
    vit = timm.create_model("vit_tiny_patch16_224", pretrained=False, num_classes=0, img_size=64).eval()
    keys = {k: v.shape for k, v in vit.state_dict().items()}
    x = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        ref = vit(x)
        assert convert_linears(vit) == 4 * len(vit.blocks)  # qkv, proj, fc1, fc2
        out = vit(x)
    assert {k: v.shape for k, v in vit.state_dict().items()} == keys
    blk = vit.blocks[0]
    assert isinstance(blk.mlp.act, nn.Identity) and blk.mlp.fc1.act == "gelu" and blk.attn.qkv.act == "none"
    assert out.dtype == torch.float32  # LayerNorms and the residual stream stay fp32
    assert _rel(out, ref) < 1e-2
    assert convert_linears(vit) == 0  # idempotent


def test_convert_linears_does_not_fuse_where_act_is_not_right_after_fc1():
    from timm.layers import GluMlp

    torch.manual_seed(0)
    glu = GluMlp(16, 32, act_layer=nn.GELU).eval()  # act on one half of fc1's output
    x = torch.randn(3, 16)
    with torch.no_grad():
        ref = glu(x)
        convert_linears(glu)
        out = glu(x)
    assert isinstance(glu.act, nn.GELU) and glu.fc1.act == "none"
    assert _rel(out, ref) < 1e-2


def test_convert_linears_leaves_multihead_attention_alone():
    mha = nn.MultiheadAttention(16, 2, batch_first=True)
    seq = nn.Sequential(nn.Linear(16, 16))
    seq.add_module("mha", mha)
    assert convert_linears(seq) == 1 and type(mha.out_proj) is not BF16Linear


@pytest.mark.parametrize("name,mode", [("mae_vit_small", "linear"), ("sup_vit_base", "linear"),
                                       ("dinov2_vits14", "linear"), ("vc1_vit_base", "linear"),
                                       ("sup_resnet50", "autocast"), ("r3m_resnet18", "autocast"),
                                       ("clip_vit_b32.openai", "cast")])
def test_every_frozen_family_in_bf16_is_within_1e2_of_fp32(name, mode):
    x = torch.randint(0, 256, (2, 3, 112, 112), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    f32 = create_encoder(name, precision="fp32", seed=1)
    b16 = create_encoder(name, precision="bf16", seed=1)
    assert b16.bf16_mode == mode and f32.bf16_mode is None
    assert sorted(b16.backbone.state_dict()) == sorted(f32.backbone.state_dict())
    assert b16.num_parameters() == f32.num_parameters()
    a, b = f32(x), b16(x)
    assert b.dtype == torch.float32 and torch.isfinite(b).all()
    assert _rel(b, a) < 1e-2


def test_trainable_encoders_are_not_converted():
    enc = create_encoder("mae_vit_tiny", finetune=True, precision="bf16")
    assert enc.bf16_mode is None
    assert not any(isinstance(m, BF16Linear) for m in enc.modules())
    assert all(p.requires_grad and p.dtype == torch.float32 for p in enc.parameters())
