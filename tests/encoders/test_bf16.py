"""bf16 inference of frozen encoders on public torch APIs only: per-entry modes, accuracy, auto precision."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

import encoders.base as base
from encoders import create_encoder, resolve_precision


pytestmark = pytest.mark.usefixtures("private_cache")


def _rel(a, b):
    return float((a.float() - b.float()).norm() / b.float().norm())


@pytest.mark.parametrize("name,mode", [("mae_vit_small", "autocast"), ("sup_vit_base", "autocast"),
                                       ("dinov2_vits14", "autocast"), ("vc1_vit_base", "autocast"),
                                       ("sup_resnet50", "autocast"), ("r3m_resnet18", "autocast"),
                                       ("clip_vit_b32.openai", "cast")])
def test_every_frozen_family_in_bf16_is_within_1e2_of_fp32(name, mode):
    x = torch.randint(0, 256, (2, 3, 112, 112), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    f32 = create_encoder(name, precision="fp32", seed=1)
    b16 = create_encoder(name, precision="bf16", seed=1)
    assert b16.bf16_mode == mode and f32.bf16_mode is None
    assert {k: v.shape for k, v in b16.backbone.state_dict().items()} == \
        {k: v.shape for k, v in f32.backbone.state_dict().items()}
    a, b = f32(x), b16(x)
    assert b.dtype == torch.float32 and torch.isfinite(b).all()
    assert 0 < _rel(b, a) < 1e-2  # bf16 did run, and stays close


def test_autocast_mode_keeps_fp32_weights_and_modules():
    f32 = create_encoder("mae_vit_tiny", precision="fp32")
    b16 = create_encoder("mae_vit_tiny", precision="bf16")
    assert [type(m) for m in b16.modules()] == [type(m) for m in f32.modules()]  # nothing swapped
    assert all(p.dtype == torch.float32 for p in b16.parameters())


@pytest.mark.parametrize("cuda,native,want", [(False, False, "fp32"), (False, True, "bf16"), (True, False, "fp32")])
def test_auto_picks_bf16_only_where_the_model_runs_on_fast_bf16_hardware(monkeypatch, cuda, native, want):
    """A visible GPU does not make a CPU model bf16: precision follows the model's device."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: cuda)
    monkeypatch.setattr(base, "cpu_has_bf16", lambda: native)
    assert resolve_precision("auto", trainable=False) == want
    assert resolve_precision("auto", trainable=False, device="cuda:0") == ("bf16" if cuda else "fp32")
    assert resolve_precision("auto", trainable=True) == "fp32"
    assert resolve_precision("bf16", trainable=False) == "bf16"
    if not cuda:
        enc = create_encoder("mae_vit_tiny")
        assert enc.precision == want and enc.bf16_mode == (None if want == "fp32" else "autocast")


@pytest.mark.parametrize("flags,want", [("fpu avx512f avx512bw", False), ("avx512f avx512_bf16", True),
                                        ("avx512f amx_bf16 amx_tile", True), (None, False)])
def test_cpu_has_bf16_reads_the_cpu_flags(monkeypatch, flags, want):
    class FakePath:
        def __init__(self, path):
            assert path == "/proc/cpuinfo"

        def read_text(self):
            if flags is None:
                raise OSError("no /proc here")
            return f"processor\t: 0\nflags\t\t: {flags}\n"

    monkeypatch.setattr(base, "Path", FakePath)
    assert base.cpu_has_bf16.__wrapped__() is want


def test_trainable_encoders_keep_fp32_weights_and_train_under_bf16():
    enc = create_encoder("mae_vit_tiny", finetune=True, precision="bf16")
    assert enc.bf16_mode is None and enc.precision == "bf16"
    assert all(p.requires_grad and p.dtype == torch.float32 for p in enc.parameters())
    x = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    out = enc(x)
    assert out.dtype == torch.float32
    out.pow(2).sum().backward()
    assert enc.backbone.vit.blocks[0].attn.qkv.weight.grad.abs().sum() > 0


def test_encoders_use_no_private_torch_attribute():
    # the rule: no private torch op or attribute in product code outside a pinned compat module
    private = re.compile(r"\btorch(?:\.\w+)*\._[a-z]\w*")
    src = Path(base.__file__).parent
    hits = [f"{f.name}: {m.group(0)}" for f in sorted(src.glob("*.py")) for m in private.finditer(f.read_text())]
    assert hits == []
