"""Encoder registry, Encoder semantics, preprocessing, precision and safe strict loading (offline, CPU)."""

from __future__ import annotations

import os
import pickle

import pytest
import timm
import torch

from encoders import create_encoder, declare_checkpoint, get_cfg, list_aliases, list_encoders
from encoders.mae import build_vit, checkpoint_meta
from mvp_tr.core.checkpoint import CheckpointError, atomic_save, record_sha256, save_state_dict_file, sha256_file


def _imgs(n=2, h=60, w=80, seed=0):
    return torch.randint(0, 256, (n, 3, h, w), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


pytestmark = pytest.mark.usefixtures("private_cache")


def _timm_ref(name, seed=0, **kw):
    torch.manual_seed(seed)
    return timm.create_model(name, pretrained=False, num_classes=0, **kw).eval()


def _mae_sd(ref):
    """A MAE-pretraining-style state dict: encoder + decoder keys + mask token."""
    sd = dict(ref.state_dict())
    d = ref.embed_dim
    sd["mask_token"] = torch.zeros(1, 1, 512)
    sd["decoder_embed.weight"] = torch.randn(512, d)
    sd["decoder_pred.bias"] = torch.randn(768)
    return sd


# ------------------------------------------------------------------ registry
def test_registry_names_aliases_and_unknown():
    names = list_encoders()
    assert {"mae_vit_tiny", "mae_vit_small.mvp_hoi", "mae_vit_base.mvp_ego", "mae_vit_large_256.mvp_ego",
            "scratch_convnet", "scratch_vit_base", "scratch_resnet18", "scratch_resnet50"} <= set(names)
    assert list_encoders("scratch") == sorted(n for n in names if n.startswith("scratch_"))
    assert list_aliases()["mae"] == "mae_vit_base.mvp_ego"  # MVP ViT-B, as in recipes.compare
    # one alias per entry at most: no second short name for the same weights
    assert len(set(list_aliases().values())) == len(list_aliases())
    assert list_aliases()["scratch"] == "scratch_vit_base"
    assert get_cfg("mae_vit_small").name == "mae_vit_small.mvp_hoi"  # untagged -> default tag, like timm
    c = get_cfg("mae_vit_small.mvp_hoi")
    assert (c.params["num_heads"], c.embed_dim, c.input_size) == (12, 384, 224)
    big = get_cfg("mae_vit_large_256")
    assert (big.input_size, big.params["num_heads"], big.embed_dim) == (256, 16, 1024)
    with pytest.raises(ValueError, match=r"unknown encoder 'mae_vit_smal'.*did you mean.*mae_vit_small"):
        create_encoder("mae_vit_smal")
    with pytest.raises(ValueError, match="unknown encoder family"):
        list_encoders("nope")
    with pytest.raises(ValueError, match="feature mode"):
        create_encoder("mae_vit_tiny", feature="avg")
    with pytest.raises(ValueError, match="precision"):
        create_encoder("mae_vit_tiny", precision="fp16")
    with pytest.raises(ValueError, match="weights must be"):
        create_encoder("mae_vit_tiny", weights=None)


def test_mvp_vits_has_12_heads_and_timm_layout():
    vit = build_vit("vit_small")
    assert vit.blocks[0].attn.num_heads == 12 and vit.embed_dim == 384 and vit.num_classes == 0
    assert vit.norm.eps == 1e-6 and vit.blocks[0].attn.qkv.bias is not None
    with torch.device("meta"):  # shapes only, nothing allocated
        big = build_vit("vit_large_256")
    assert big.pos_embed.shape == (1, 257, 1024) and big.blocks[0].attn.num_heads == 16 and len(big.blocks) == 24
    ref = _timm_ref("vit_small_patch16_224", num_heads=12)
    assert set(ref.state_dict()) == set(vit.state_dict())


def test_random_init_is_seeded_and_leaves_global_rng_alone():
    x = _imgs(2)
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    ea = create_encoder("mae_vit_tiny", seed=0, precision="fp32")
    after = torch.rand(1)
    eb = create_encoder("mae_vit_tiny", seed=0, precision="fp32")
    ec = create_encoder("mae_vit_tiny", seed=1, precision="fp32")
    a, b, c = ea(x), eb(x), ec(x)
    assert torch.equal(before, after)
    assert torch.equal(a, b) and (a - c).abs().max() > 1e-2
    assert ea.fingerprint == eb.fingerprint != ec.fingerprint
    assert ea.fingerprint != create_encoder("mae_vit_tiny", seed=0, precision="fp32", feature="mean").fingerprint
    assert ea.fingerprint != create_encoder("mae_vit_tiny", seed=0, precision="bf16").fingerprint


# ------------------------------------------------------------------ semantics
def test_frozen_stays_frozen_finetune_and_scratch_train():
    enc = create_encoder("mae_vit_tiny")
    enc.train()
    assert not enc.trainable and not enc.training and not any(p.requires_grad for p in enc.parameters())
    assert not enc(_imgs(1)).requires_grad
    ft = create_encoder("mae_vit_tiny", finetune=True)
    ft.train()
    assert ft.trainable and ft.training and ft.precision == "fp32"
    ft(_imgs(2)).pow(2).sum().backward()  # (a plain sum of LayerNorm outputs has zero gradient)
    assert ft.backbone.vit.blocks[0].attn.qkv.weight.grad.abs().sum() > 0
    sc = create_encoder("scratch_convnet")
    assert sc.trainable and all(p.requires_grad for p in sc.parameters())
    sc(_imgs(2)).pow(2).sum().backward()
    assert all(p.grad is not None for p in sc.parameters())
    with pytest.raises(ValueError, match="uint8"):
        enc(torch.rand(1, 3, 8, 8))


def test_preprocess_passthrough_resize_and_crop():
    enc = create_encoder("mae_vit_tiny", precision="fp32")
    x = _imgs(2, 224, 224)
    mean, std = torch.tensor(enc.cfg.mean).view(1, 3, 1, 1), torch.tensor(enc.cfg.std).view(1, 3, 1, 1)
    torch.testing.assert_close(enc.preprocess(x), (x.float() / 255 - mean) / std, rtol=0, atol=1e-5)  # no resize
    assert enc.preprocess(_imgs(3, 120, 160)).shape == (3, 3, 224, 224)
    # "shortest" rule == torchvision Resize(int) + CenterCrop on the same tensor
    import torchvision.transforms.v2.functional as TF

    enc.cfg = enc.cfg.replace(resize="shortest", resize_size=248, interpolation="bicubic")
    y = _imgs(2, 120, 200)
    ref = TF.center_crop(TF.resize(y.float(), [248], interpolation=TF.InterpolationMode.BICUBIC, antialias=True)
                         .clamp(0, 255), [224, 224])
    torch.testing.assert_close(enc.preprocess(y), (ref / 255 - mean) / std, rtol=0, atol=1e-4)


def test_feature_modes_and_leading_dims():
    x = _imgs(6, 32, 32).view(2, 3, 3, 32, 32)
    cls = create_encoder("mae_vit_tiny", precision="fp32")
    mean = create_encoder("mae_vit_tiny", precision="fp32", feature="mean")
    patch = create_encoder("mae_vit_tiny", precision="fp32", feature="patch")
    p = patch(x)
    assert p.shape == (2, 3, 196, 192) and patch.feature_shape == (196, 192)
    torch.testing.assert_close(mean(x), p.mean(-2), rtol=0, atol=1e-5)
    ref = cls.backbone.vit.forward_features(cls.preprocess(x))[:, 0].view(2, 3, 192)
    torch.testing.assert_close(cls(x), ref, rtol=0, atol=1e-5)
    # grid: the 14 x 14 patch tokens pooled to 3 x 3 cells (adaptive: cell rows 0-4, 4-9, 9-14), flattened cell by cell
    grid = create_encoder("mae_vit_tiny", precision="fp32", feature="grid")
    g = grid(x)
    assert g.shape == (2, 3, 9 * 192) and grid.feature_shape == (9 * 192,)
    tokens = p.view(2, 3, 14, 14, 192)
    torch.testing.assert_close(g[..., :192], tokens[:, :, 0:5, 0:5].mean((2, 3)), rtol=0, atol=1e-5)  # top left
    torch.testing.assert_close(g[..., 5 * 192:6 * 192], tokens[:, :, 4:10, 9:14].mean((2, 3)), rtol=0, atol=1e-5)  # middle right


def test_bf16_features_within_1e2_of_fp32():
    x = _imgs(4, 96, 96)
    f32 = create_encoder("mae_vit_small", precision="fp32")
    b16 = create_encoder("mae_vit_small", precision="bf16")
    a, b = f32(x), b16(x)
    assert b.dtype == torch.float32 and b16.precision == "bf16"
    rel = (a - b).norm() / a.norm()
    assert rel < 1e-2, float(rel)


# ------------------------------------------------------------------ local files
def test_local_mae_container_equals_reference_timm_forward(tmp_path):
    ref = _timm_ref("vit_tiny_patch16_224", seed=3)  # timm's own ViT-Ti: 192/12/3, like MVP's layout
    path = tmp_path / "enc.pth"
    meta = checkpoint_meta("vit_tiny", description="pretrained here on 40 sim frames, 2 epochs")
    atomic_save({"model": _mae_sd(ref), "meta": meta, "epoch": 2}, path)
    enc = create_encoder("mae_vit_tiny", weights=str(path), precision="fp32")
    x = _imgs(3, 100, 120)
    with torch.no_grad():
        want = ref(enc.preprocess(x))  # CLS after the final LayerNorm
    torch.testing.assert_close(enc(x), want, rtol=0, atol=1e-5)
    sha = sha256_file(path)
    assert enc.weights_id == sha and enc.weights == str(path)
    assert str(path) in enc.weights_description and sha[:12] in enc.weights_description
    assert "pretrained here on 40 sim frames, 2 epochs" in enc.weights_description
    # bare state dict
    bare = tmp_path / "bare.pt"
    torch.save(ref.state_dict(), bare)
    torch.testing.assert_close(create_encoder("mae_vit_tiny", weights=bare, precision="fp32")(x), want, rtol=0, atol=1e-5)


def test_safetensors_twin_is_preferred(tmp_path):
    a, b = _timm_ref("vit_tiny_patch16_224", seed=1), _timm_ref("vit_tiny_patch16_224", seed=2)
    atomic_save({"model": a.state_dict()}, tmp_path / "w.pth")
    save_state_dict_file(b.state_dict(), tmp_path / "w.safetensors", metadata={"description": "st twin"})
    enc = create_encoder("mae_vit_tiny", weights=tmp_path / "w.pth", precision="fp32")
    x = _imgs(2, 224, 224)
    with torch.no_grad():
        torch.testing.assert_close(enc(x), b(enc.preprocess(x)), rtol=0, atol=1e-5)
    assert "w.safetensors" in enc.weights_description and "st twin" in enc.weights_description


def test_wrong_shape_checkpoint_names_the_file(tmp_path):
    path = tmp_path / "small.pth"
    atomic_save({"model": build_vit("vit_small").state_dict()}, path)
    with pytest.raises(CheckpointError, match=r"small\.pth.*(shape|does not fit)"):
        create_encoder("mae_vit_tiny", weights=path)
    extra = tmp_path / "extra.pth"
    sd = dict(build_vit("vit_tiny").state_dict(), **{"head.weight": torch.zeros(10, 192)})
    atomic_save({"model": sd}, extra)
    with pytest.raises(CheckpointError, match=r"extra\.pth.*unexpected keys \['head.weight'\]"):
        create_encoder("mae_vit_tiny", weights=extra)
    missing = tmp_path / "missing.pth"
    atomic_save({"model": {k: v for k, v in build_vit("vit_tiny").state_dict().items() if k != "norm.weight"}}, missing)
    with pytest.raises(CheckpointError, match=r"missing\.pth.*missing keys \['norm.weight'\]"):
        create_encoder("mae_vit_tiny", weights=missing)


def test_12_vs_6_heads_trap_is_caught(tmp_path):
    six = _timm_ref("vit_small_patch16_224", seed=0)  # timm ViT-S: 6 heads, same shapes as MVP's 12
    assert six.blocks[0].attn.num_heads == 6
    declared = tmp_path / "six.pth"
    atomic_save({"model": six.state_dict(), "meta": {"arch": "vit_small_patch16_224", "num_heads": 6}}, declared)
    with pytest.raises(CheckpointError, match=r"six\.pth declares a different architecture.*num_heads=6 \(entry has 12\)"):
        create_encoder("mae_vit_small", weights=declared)
    unlabelled = tmp_path / "unlabelled.pth"
    atomic_save({"model": six.state_dict()}, unlabelled)
    with pytest.raises(CheckpointError, match=r"unlabelled\.pth declares no architecture.*declare_checkpoint"):
        create_encoder("mae_vit_small", weights=unlabelled)
    # declared as MVP ViT-S (12 heads) it loads, and equals a 12-head reference forward
    twelve = _timm_ref("vit_small_patch16_224", seed=4, num_heads=12)
    mine = tmp_path / "mine.pth"
    atomic_save({"model": _mae_sd(twelve)}, mine)
    out = declare_checkpoint(mine, "mae_vit_small", description="my 12-head ViT-S")
    enc = create_encoder("mae_vit_small", weights=out, precision="fp32")
    x = _imgs(2, 224, 224)
    with torch.no_grad():
        torch.testing.assert_close(enc(x), twelve(enc.preprocess(x)), rtol=0, atol=1e-5)
        assert (six(enc.preprocess(x)) - enc(x)).abs().max() > 1e-3  # the 6-head reading really differs
    assert "my 12-head ViT-S" in enc.weights_description


def test_malicious_pickle_refused_and_side_effect_never_happens(tmp_path, malicious):
    path = tmp_path / "evil.pth"
    with open(path, "wb") as f:
        pickle.dump({"model": malicious.payload}, f)
    torch_path = tmp_path / "evil_torch.pth"
    torch.save({"model": {"w": malicious.payload}}, torch_path)
    for p in (path, torch_path):
        with pytest.raises(CheckpointError, match=rf"{p.name}.*refused for safety|{p.name}.*not a torch"):
            create_encoder("mae_vit_tiny", weights=p)
    assert not malicious.fired
    # through the published path too: a recorded hash does not make it loadable
    from encoders.weights import published_cache_path

    cfg = get_cfg("mae_vit_small.mvp_hoi")
    dest = published_cache_path(cfg)
    dest.write_bytes(torch_path.read_bytes())
    record_sha256(cfg.file, sha256_file(dest))
    with pytest.raises(CheckpointError, match="refused for safety"):
        create_encoder("mae_vit_small.mvp_hoi", weights="published")
    assert not malicious.fired


def test_truncated_zero_length_and_wrong_hash_rejected(tmp_path, monkeypatch):
    good = tmp_path / "good.pth"
    atomic_save({"model": build_vit("vit_tiny").state_dict()}, good)
    trunc = tmp_path / "trunc.pth"
    trunc.write_bytes(good.read_bytes()[:-1])
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    for p in (trunc, empty, tmp_path / "absent.pth"):
        with pytest.raises(CheckpointError, match=p.name):
            create_encoder("mae_vit_tiny", weights=p)
    # published: the MVP md5 prefix does not match a stand-in placed in the cache -> rejected, not kept
    from encoders.weights import published_cache_path

    cfg = get_cfg("mae_vit_small.mvp_hoi")
    dest = published_cache_path(cfg)
    dest.write_bytes(good.read_bytes())
    with pytest.raises(CheckpointError, match=rf"{cfg.file}.*md5"):
        create_encoder("mae_vit_small.mvp_hoi", weights="published")
    assert not dest.exists()
    # a verified download (file:// URL) with a wrong pinned sha256 is not kept in the cache either
    monkeypatch.delenv("HF_HUB_OFFLINE")
    from encoders.weights import fetch_published

    bad = cfg.replace(url=good.as_uri(), sha256="0" * 64, md5_prefix=None)
    with pytest.raises(CheckpointError, match=rf"{cfg.file}.*sha256"):
        fetch_published(bad)
    assert not dest.exists() and not list(dest.parent.glob("*.part"))
    ok = cfg.replace(url=good.as_uri(), sha256=sha256_file(good), md5_prefix=None)
    assert fetch_published(ok) == dest and sha256_file(dest) == sha256_file(good)


def test_published_offline_fails_at_once_with_file_url_and_cache_path(no_network):
    cfg = get_cfg("mae_vit_base.mvp_ego")
    with pytest.raises(CheckpointError) as e:
        create_encoder("mae", weights="published")
    assert no_network == []  # failed at once: no connection was even attempted
    msg = str(e.value)
    assert cfg.file in msg and cfg.url in msg and os.environ["MVP_TR_HOME"] in msg
    with pytest.raises(ValueError, match="no published weights"):
        create_encoder("mae_vit_tiny", weights="published")


def test_published_mvp_stand_in_loads_exactly(tmp_path):
    """A 12-head ViT-S stand-in in MVP's container, placed in the cache with its hash recorded."""
    from encoders.weights import published_cache_path

    twelve = _timm_ref("vit_small_patch16_224", seed=5, num_heads=12)
    cfg = get_cfg("mae_vit_small.mvp_hoi")
    dest = published_cache_path(cfg)
    atomic_save({"model": _mae_sd(twelve)}, dest)
    record_sha256(cfg.file, sha256_file(dest))
    enc = create_encoder("mae_vit_small.mvp_hoi", weights="published", precision="fp32")
    x = _imgs(2, 224, 224)
    with torch.no_grad():
        torch.testing.assert_close(enc(x), twelve(enc.preprocess(x)), rtol=0, atol=1e-5)
    assert enc.weights_description.startswith("published mvp_hoi weights") and enc.weights_id == sha256_file(dest)
    # the same file given as a local path is recognised by its recorded hash: no declaration needed
    assert create_encoder("mae_vit_small", weights=dest, precision="fp32").weights_id == enc.weights_id


def test_mae_export_at_declared_112px_builds_at_that_size(tmp_path):
    """The project's own MAE exports (meta img_size=112) load into mae_vit_tiny at 112 px."""
    ref = _timm_ref("vit_tiny_patch16_224", seed=6, img_size=112)
    path = tmp_path / "sim112.pth"
    atomic_save({"model": _mae_sd(ref), "meta": dict(checkpoint_meta("vit_tiny"), img_size=112,
                                                      description="pretrained here")}, path)
    enc = create_encoder("mae_vit_tiny", weights=path, precision="fp32")
    assert enc.input_size == 112 and enc.cfg.params["img_size"] == 112 and "input 112 px" in enc.weights_description
    x = _imgs(2, 224, 224)
    assert enc.preprocess(x).shape == (2, 3, 112, 112)
    with torch.no_grad():
        torch.testing.assert_close(enc(x), ref(enc.preprocess(x)), rtol=0, atol=1e-5)
    assert enc.fingerprint != create_encoder("mae_vit_tiny", precision="fp32").fingerprint
    lie = tmp_path / "lie.pth"  # declares 112 px but holds 224-px weights: shapes disagree -> error
    atomic_save({"model": build_vit("vit_tiny").state_dict(), "meta": {"img_size": 112}}, lie)
    with pytest.raises(CheckpointError, match=r"lie\.pth.*pos_embed"):
        create_encoder("mae_vit_tiny", weights=lie)


def test_non_allowlisted_global_is_refused_without_unsafe_retry(tmp_path, monkeypatch):
    """A MAE *training* checkpoint keeps an argparse.Namespace: refused, never retried unsafely."""
    import argparse

    calls = []
    real_load = torch.load

    def spy(*a, **kw):
        calls.append(kw.get("weights_only"))
        return real_load(*a, **kw)

    monkeypatch.setattr(torch, "load", spy)
    path = tmp_path / "checkpoint-799.pth"
    torch.save({"model": build_vit("vit_tiny").state_dict(), "args": argparse.Namespace(lr=1.5e-4)}, path)
    with pytest.raises(CheckpointError, match=r"checkpoint-799\.pth.*refused for safety"):
        create_encoder("mae_vit_tiny", weights=path)
    assert calls == [True]


def test_list_command_prints_the_table(capsys):
    from encoders.__main__ import main

    assert main(["list", "--family", "mae"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["name", "family", "params", "embed_dim", "input", "licence", "published", "aliases"]
    rows = {line.split()[0]: line.split() for line in out[2:]}
    assert set(rows) == set(list_encoders("mae"))
    assert rows["mae_vit_small.mvp_hoi"][2:5] == ["21.7M", "384", "224"]
    assert rows["mae_vit_large_256.mvp_ego"][2:5] == ["303.4M", "1024", "256"]
    assert "missing" in rows["mae_vit_base.mvp_ego"] and "mae" in rows["mae_vit_base.mvp_ego"]
    assert main(["list", "--family", "nope"]) == 2
