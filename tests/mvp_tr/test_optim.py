"""mvp_tr.optim (the one weight-decay rule and warm-up + cosine schedule of BC and MAE) and the
process-state guard both trainers run under (mvp_tr.core.runtime.torch_state)."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
import torch

from mvp_tr.core.runtime import torch_state
from mvp_tr.mae.model import MAEConfig, MaskedAutoencoder
from mvp_tr.optim import lr_at, no_weight_decay, param_groups, warmup_cosine


# ----------------------------------------------------------------------------- parameter groups
def test_no_decay_on_norms_biases_tokens_and_position_embeddings():
    m = torch.nn.Module()
    m.lin = torch.nn.Linear(4, 4)
    m.conv = torch.nn.Conv2d(3, 4, 2)
    m.norm = torch.nn.LayerNorm(4)
    m.bn = torch.nn.BatchNorm2d(4)
    m.cls_token = torch.nn.Parameter(torch.zeros(1, 1, 4))
    m.reg_token = torch.nn.Parameter(torch.zeros(1, 2, 4))
    m.pos_embed = torch.nn.Parameter(torch.zeros(1, 5, 4))
    m.tokenizer = torch.nn.Linear(4, 4)  # a module *named* like a token is still a weight matrix
    m.frozen = torch.nn.Linear(4, 4).requires_grad_(False)
    decay, no_decay = param_groups(m, 0.05)
    names = {id(p): n for n, p in m.named_parameters()}
    assert [names[id(p)] for p in decay["params"]] == ["lin.weight", "conv.weight", "tokenizer.weight"]
    assert {names[id(p)] for p in no_decay["params"]} == {
        "lin.bias", "conv.bias", "norm.weight", "norm.bias", "bn.weight", "bn.bias", "cls_token", "reg_token",
        "pos_embed", "tokenizer.bias"}
    order = [n for n, _ in m.named_parameters() if n in {names[id(p)] for p in no_decay["params"]}]
    assert [names[id(p)] for p in no_decay["params"]] == order  # named_parameters() order: optimizer states line up
    assert (decay["weight_decay"], no_decay["weight_decay"]) == (0.05, 0.0)
    assert no_weight_decay("blocks.3.attn.qkv.weight", torch.zeros(6, 2)) is False


def test_the_mae_gets_maes_groups():
    torch.manual_seed(0)
    mae = MaskedAutoencoder(MAEConfig(arch="custom", img_size=32, patch_size=8, embed_dim=32, depth=2, num_heads=2,
                                      decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2))
    decay, no_decay = param_groups(mae, 0.05)
    names = {id(p): n for n, p in mae.named_parameters()}
    # MAE's optim_factory.add_weight_decay: 1-d parameters and the tokens skip decay; frozen pos_embed is left out
    assert {names[id(p)] for p in decay["params"]} == {n for n, p in mae.named_parameters()
                                                       if p.requires_grad and p.ndim > 1 and "token" not in n}
    assert {"encoder.cls_token", "mask_token"} <= {names[id(p)] for p in no_decay["params"]}


# ----------------------------------------------------------------------------- schedule
def test_lr_at_warms_up_linearly_then_follows_a_half_cosine_to_the_floor():
    assert [lr_at(t, 2.0, 10, 2) for t in (0, 1, 2)] == [0.0, 1.0, 2.0]
    assert lr_at(6, 2.0, 10, 2) == pytest.approx(1.0)
    assert lr_at(10, 2.0, 10, 2, min_lr=0.1) == pytest.approx(0.1) == lr_at(50, 2.0, 10, 2, min_lr=0.1)
    assert lr_at(3, 1.0, 10, 0) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.3)))  # no warm-up
    curve = [lr_at(t / 10, 1.0, 10, 2) for t in range(101)]
    assert all(a <= b for a, b in zip(curve[:20], curve[1:21])) and all(a >= b for a, b in zip(curve[20:], curve[21:]))


def test_warmup_cosine_steps_lr_at_per_optimizer_step():
    w = torch.nn.Parameter(torch.zeros(2))
    opt = torch.optim.AdamW([w], lr=0.5)
    sched = warmup_cosine(opt, total_steps=20, warmup_steps=4, min_ratio=0.1)
    seen = []
    for _ in range(20):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    want = [lr_at(s, 0.5, 20, 4, min_lr=0.05) for s in range(20)]
    np.testing.assert_allclose(seen, want, rtol=1e-12, atol=1e-15)
    assert seen[0] == 0.0 and seen[4] == pytest.approx(0.5)


# ----------------------------------------------------------------------------- process state
def _flushing() -> bool:
    return torch.tensor([1e-40]).mul(1.0).item() == 0.0


def _state() -> dict:
    return {"threads": torch.get_num_threads(), "deterministic": torch.are_deterministic_algorithms_enabled(),
            "warn_only": torch.is_deterministic_algorithms_warn_only_enabled(), "flushing": _flushing(),
            "torch": torch.get_rng_state(), "numpy": np.random.get_state()[1].copy(), "python": random.getstate()}


def _same(a: dict, b: dict) -> bool:
    return (all(a[k] == b[k] for k in ("threads", "deterministic", "warn_only", "flushing", "python"))
            and torch.equal(a["torch"], b["torch"]) and np.array_equal(a["numpy"], b["numpy"]))


@pytest.fixture()
def known_state():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.set_flush_denormal(False)
    torch.manual_seed(5), np.random.seed(5), random.seed(5)
    yield _state()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(False)
    torch.set_flush_denormal(False)


def test_torch_state_sets_each_setting_inside_and_restores_it(known_state):
    if not torch.set_flush_denormal(False):
        pytest.skip("this CPU cannot flush denormals (no SSE3): runs on any x86-64 or ARM CPU where torch.set_flush_denormal returns True")
    with torch_state(threads=1, deterministic=False, flush_denormal=True, seed=3):
        assert torch.get_num_threads() == 1 and not torch.are_deterministic_algorithms_enabled() and _flushing()
        assert torch.equal(torch.rand(3), torch.rand(3, generator=torch.Generator().manual_seed(3)))  # seeded
        random.seed(0), np.random.seed(0), torch.rand(10)  # a body may reseed or draw from any RNG
    assert _same(_state(), known_state)


def test_torch_state_seeds_like_manual_seed():
    with torch_state(seed=11):
        a = torch.rand(4)
    torch.manual_seed(11)
    assert torch.equal(a, torch.rand(4))


def test_torch_state_restores_after_an_exception(known_state):
    with pytest.raises(KeyError, match="boom"):
        with torch_state(threads=1, deterministic=False, flush_denormal=True, seed=0):
            torch.rand(5), np.random.rand(5), random.random()
            raise KeyError("boom")
    assert _same(_state(), known_state)


def test_torch_state_leaves_settings_it_was_not_given_alone(known_state):
    with torch_state():
        torch.set_num_threads(1)  # the block's own change is not undone: torch_state guards what it sets
        torch.rand(3)
    assert torch.get_num_threads() == 1 and not torch.equal(torch.get_rng_state(), known_state["torch"])
    torch.set_num_threads(2)
    with torch_state(threads=1):
        with torch_state(threads=2, deterministic=False):
            assert torch.get_num_threads() == 2 and not torch.are_deterministic_algorithms_enabled()
        assert torch.get_num_threads() == 1 and torch.is_deterministic_algorithms_warn_only_enabled()
    assert torch.get_num_threads() == 2
