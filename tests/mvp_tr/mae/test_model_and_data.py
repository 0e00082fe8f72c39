"""MAE model, data pipeline (bad and odd files, decompression bombs, runs of bad files, empty sources), video
extraction, sampler resume and sim frames."""

from __future__ import annotations

import io
import json
import logging
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from mvp_tr.mae.data import BadDataError, DataConfig, MAEImageDataset, ResumableDistributedSampler, SourceConfig, build_mixture, decode_image, list_images
from mvp_tr.mae.video import extract_video_frames
from mvp_tr.mae.model import MAEConfig, MaskedAutoencoder, patchify, sincos_pos_embed_2d, unpatchify
from mvp_tr.optim import lr_at, param_groups

TINY = dict(arch="custom", img_size=32, patch_size=8, embed_dim=32, depth=2, num_heads=2,
            decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2)


def tiny_mae(**kw) -> MaskedAutoencoder:
    torch.manual_seed(0)
    return MaskedAutoencoder(MAEConfig(**{**TINY, **kw}))


# ----------------------------------------------------------------------------- model
def test_sincos_matches_mae_formula():
    pe = sincos_pos_embed_2d(8, 3)  # [1+9, 8]
    assert pe.shape == (10, 8) and pe[0].abs().sum() == 0
    # patch (row 1, col 2): first half encodes the column (MAE's meshgrid(w, h) order), second the row
    omega = 1.0 / 10000 ** (np.arange(2) / 2.0)
    col, row = 2.0, 1.0
    want = np.concatenate([np.sin(col * omega), np.cos(col * omega), np.sin(row * omega), np.cos(row * omega)])
    np.testing.assert_allclose(pe[1 + 1 * 3 + 2].numpy(), want, atol=1e-6)


def test_masking_is_per_sample_and_keeps_quarter():
    x = torch.randn(3, 16, 4)
    kept, mask, restore = MaskedAutoencoder.random_masking(x, 0.75)
    assert kept.shape == (3, 4, 4)
    assert mask.sum(1).tolist() == [12.0, 12.0, 12.0]
    assert not torch.equal(mask[0], mask[1])  # different masks per sample
    # kept tokens are exactly the unmasked ones
    for b in range(3):
        vis = x[b][mask[b] == 0]
        assert torch.equal(torch.sort(vis, 0).values, torch.sort(kept[b], 0).values)
    assert torch.equal(torch.gather(torch.argsort(restore, 1), 1, restore), torch.arange(16).expand(3, 16))


def test_loss_only_on_masked_patches_and_norm_pix():
    mae = tiny_mae()
    imgs = torch.randn(2, 3, 32, 32)
    _, pred, mask = mae(imgs)
    target = mae.target(imgs)
    # normalised per patch
    torch.testing.assert_close(target.mean(-1), torch.zeros(2, 16), atol=1e-5, rtol=0)
    base = mae.forward_loss(imgs, pred, mask)
    changed = pred.detach().clone()
    changed[mask == 0] += 100.0  # visible patches do not count
    assert torch.allclose(mae.forward_loss(imgs, changed, mask), base)
    changed[mask == 1] = target[mask == 1]  # perfect masked predictions -> zero loss
    assert mae.forward_loss(imgs, changed, mask).item() < 1e-10
    raw = tiny_mae(norm_pix_loss=False)
    torch.testing.assert_close(raw.target(imgs), patchify(imgs, 8))


def test_patchify_roundtrip_and_shapes():
    x = torch.randn(2, 3, 32, 32)
    assert patchify(x, 8).shape == (2, 16, 192)
    assert torch.equal(unpatchify(patchify(x, 8), 8), x)


def test_encoder_is_timm_vit_with_fixed_pos_embed_and_sdpa(monkeypatch):
    import torch.nn.functional as F
    from timm.models.vision_transformer import VisionTransformer

    mae = MaskedAutoencoder(MAEConfig(arch="vit_tiny", decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2))
    assert isinstance(mae.encoder, VisionTransformer)
    assert not mae.encoder.pos_embed.requires_grad and mae.decoder_pos_embed.requires_grad is False
    keys = set(mae.encoder.state_dict())
    assert {"cls_token", "pos_embed", "patch_embed.proj.weight", "norm.weight", "blocks.11.attn.qkv.bias"} <= keys
    assert not any(k.startswith(("decoder", "mask_token", "head.")) and "weight" in k for k in keys)
    assert mae.encoder.blocks[0].attn.num_heads == 3 and mae.encoder.norm.eps == 1e-6
    calls = []
    real = F.scaled_dot_product_attention
    monkeypatch.setattr(F, "scaled_dot_product_attention", lambda *a, **k: calls.append(1) or real(*a, **k))
    small = tiny_mae()
    small(torch.randn(1, 3, 32, 32))
    assert len(calls) == 3  # 2 encoder + 1 decoder blocks


def test_config_errors_are_clear():
    with pytest.raises(ValueError, match="model.arch='vit_huge' is unknown"):
        MAEConfig(arch="vit_huge")
    with pytest.raises(ValueError, match="multiple of"):
        MAEConfig(arch="vit_tiny", img_size=100)
    with pytest.raises(ValueError, match="contradicts"):
        MAEConfig(arch="vit_small", num_heads=6)


def test_param_groups_and_schedule():
    mae = tiny_mae()
    decay, no_decay = param_groups(mae, 0.05)
    names = {id(p): n for n, p in mae.named_parameters()}
    assert all(names[id(p)].endswith("weight") and p.ndim >= 2 for p in decay["params"])
    nd = {names[id(p)] for p in no_decay["params"]}
    assert {"encoder.cls_token", "mask_token", "encoder.norm.weight", "decoder_pred.bias"} <= nd
    grouped = {names[id(p)] for g in (decay, no_decay) for p in g["params"]}
    assert "encoder.pos_embed" not in grouped  # fixed sin-cos: not trained at all
    assert lr_at(0.5, 2.0, 10, 1.0) == pytest.approx(1.0)
    assert lr_at(1.0, 2.0, 10, 1.0) == pytest.approx(2.0)
    assert lr_at(5.5, 2.0, 10, 1.0) == pytest.approx(1.0)
    assert lr_at(10.0, 2.0, 10, 1.0, min_lr=0.1) == pytest.approx(0.1)


# ----------------------------------------------------------------------------- bad data
def _png_bytes(arr, mode=None) -> bytes:
    b = io.BytesIO()
    Image.fromarray(arr, mode=mode).save(b, format="PNG")
    return b.getvalue()


def _bomb_png(w=40000, h=40000) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")


def make_fixtures(root: Path) -> dict[str, str]:
    """Bad and odd files (undecodable, odd modes, a decompression bomb); returns name -> expected ('bad' or 'ok')."""
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (48, 40, 3), dtype=np.uint8)
    good = io.BytesIO()
    Image.fromarray(rgb).save(good, format="JPEG")
    files = {
        "a_truncated.jpg": (good.getvalue()[: len(good.getvalue()) // 2], "bad"),
        "b_empty.jpg": (b"", "bad"),
        "c_html.jpg": (b"<!doctype html><html><body>404 not found</body></html>", "bad"),
        "d_bomb.png": (_bomb_png(), "bad"),
        "f_rgb.jpg": (good.getvalue(), "ok"),
        "g_gray.png": (_png_bytes(rgb[..., 0]), "ok"),
        "h_rgba.png": (_png_bytes(np.dstack([rgb, rgb[..., :1]]), "RGBA"), "ok"),
        "i_16bit.png": (_png_bytes(rgb[..., 0].astype(np.uint16) * 257), "ok"),
    }
    crc = bytearray(_png_bytes(rgb))
    crc[29] ^= 0xFF  # inside IHDR's CRC
    files["e_badcrc.png"] = (bytes(crc), "bad")
    for name, mode in (("j_cmyk.jpg", "CMYK"), ("k_palette.png", "P")):
        b = io.BytesIO()
        Image.fromarray(rgb).convert(mode).save(b, format="JPEG" if mode == "CMYK" else "PNG")
        files[name] = (b.getvalue(), "ok")
    root.mkdir(parents=True, exist_ok=True)
    for name, (data, _) in files.items():
        (root / name).write_bytes(data)
    return {k: v for k, (_, v) in files.items()}


def test_bad_files_skipped_with_logged_path_and_odd_modes_converted(tmp_path, caplog):
    kinds = make_fixtures(tmp_path / "imgs")
    files = list_images(tmp_path / "imgs")
    assert len(files) == len(kinds)
    for f in files:
        if kinds[f.name] == "ok":
            im = decode_image(f)
            assert im.mode == "RGB" and im.size == (40, 48)
        else:
            with pytest.raises(ValueError):
                decode_image(f)
    ds = MAEImageDataset(files, img_size=16)
    caplog.set_level(logging.WARNING, logger="mvp_tr.mae.data")
    items = [ds[(i, i)] for i in range(len(ds))]
    assert all(it["image"].dtype == torch.uint8 and it["image"].shape == (3, 16, 16) for it in items)
    # files a..e (sorted) are bad: item 0 replaces 5 of them and lands on f, item 5 is f itself
    assert [it["skipped"] for it in items[:6]] == [5, 4, 3, 2, 1, 0]
    for name, kind in kinds.items():
        if kind == "bad":
            assert any(name in r.getMessage() for r in caplog.records), name


def test_decompression_bomb_rejected_from_header(tmp_path, monkeypatch):
    from PIL import ImageFile

    decoded = []
    real_load = ImageFile.ImageFile.load
    monkeypatch.setattr(ImageFile.ImageFile, "load", lambda self: decoded.append(self) or real_load(self))
    p = tmp_path / "bomb.png"
    p.write_bytes(_bomb_png())
    with pytest.raises(ValueError, match="decompression bomb|rejected before decoding"):
        decode_image(p)
    mid = _write(tmp_path / "mid.png", _bomb_png(400, 400))
    with pytest.raises(ValueError, match="rejected before decoding"):
        decode_image(mid, max_pixels=100)
    assert decoded == []  # refused from the header: no pixel was ever decoded
    ok = tmp_path / "ok.png"  # a real image decodes, through the patched load: the check can fail
    ok.write_bytes(_png_bytes(np.zeros((8, 8, 3), np.uint8)))
    decode_image(ok)
    assert len(decoded) == 1
    assert Image.MAX_IMAGE_PIXELS is not None


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def test_consecutive_failures_abort_with_summary(tmp_path):
    for i in range(6):
        (tmp_path / f"bad{i}.jpg").write_bytes(b"<html>")
    (tmp_path / "z_ok.png").write_bytes(_png_bytes(np.zeros((8, 8, 3), np.uint8)))
    ds = MAEImageDataset(list_images(tmp_path), img_size=8, max_consecutive_failures=4)
    with pytest.raises(BadDataError, match=r"4 consecutive unreadable files .*not an image"):
        ds[(0, 0)]
    assert ds[(3, 0)]["skipped"] == 3  # bad3..bad5 then the good one


def test_empty_folder_and_empty_source_raise(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no images"):
        list_images(tmp_path / "empty")
    cfg = DataConfig(sources={"imgs": SourceConfig(kind="images", root=str(tmp_path / "empty"))})
    with pytest.raises(ValueError, match="source 'imgs'"):
        build_mixture(cfg, 16, progress=False, echo=lambda s: None)


def _write_video(path: Path, n: int, fps: int = 10, size=(32, 24)):
    av = pytest.importorskip("av", reason="video extraction needs the [data] extra (PyAV)")

    with av.open(str(path), "w") as out:  # mpeg4 (mp4v) in mp4: the moov atom is written last
        stream = out.add_stream("mpeg4", rate=fps, width=size[0], height=size[1], pix_fmt="yuv420p")
        for i in range(n):
            frame = av.VideoFrame.from_ndarray(np.full((size[1], size[0], 3), i * 5 % 255, np.uint8), format="rgb24")
            out.mux(stream.encode(frame))
        out.mux(stream.encode())


def test_video_extraction_rate_manifest_resume_and_truncated(tmp_path, caplog):
    vids = tmp_path / "vids"
    (vids / "sub").mkdir(parents=True)
    _write_video(vids / "a.mp4", 40)            # 4 s at 10 fps -> 1 fps gives 4 frames
    _write_video(vids / "sub" / "b.mp4", 20)    # 2 s -> 2 frames
    data = (vids / "a.mp4").read_bytes()
    (vids / "c_trunc.mp4").write_bytes(data[: len(data) // 3])  # moov atom (at the end) lost
    out = tmp_path / "frames"
    caplog.set_level(logging.WARNING, logger="mvp_tr.mae.data")
    m = extract_video_frames(vids, out, fps=1.0, source="toy", progress=False)
    assert m["videos"]["a.mp4"]["frames"] == 4 and m["videos"]["sub/b.mp4"]["frames"] == 2
    assert m["videos"]["a.mp4"]["size_hw"] == [24, 32]
    assert m["videos"]["c_trunc.mp4"]["status"] == "failed" and m["failed"] == 1
    assert m["total_frames"] == 6 and len(list_images(out)) == 6
    assert not (out / "c_trunc").exists() or not list((out / "c_trunc").glob("*.jpg"))
    assert any("c_trunc.mp4" in r.getMessage() for r in caplog.records)
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["total_frames"] == 6 and on_disk["source"] == "toy"
    # resumable: a recorded video is not decoded again; a missing entry is redone
    (out / "a" / "000000.jpg").unlink()
    del on_disk["videos"]["sub/b.mp4"]
    (out / "manifest.json").write_text(json.dumps(on_disk))
    m2 = extract_video_frames(vids, out, fps=1.0, source="toy", progress=False)
    assert not (out / "a" / "000000.jpg").exists() and m2["videos"]["sub/b.mp4"]["frames"] == 2
    with pytest.raises(ValueError, match="does not exist"):
        extract_video_frames(tmp_path / "nope", out, fps=1.0, progress=False)


def test_tensorboard_logger_without_the_extra_is_one_error_naming_it(tmp_path, monkeypatch):
    import importlib.util

    from mvp_tr.mae.meter import Meter

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else real(name, *a))
    with pytest.raises(ValueError, match=r"tensorboard extra: pip install -e '\.\[tensorboard\]'"):
        Meter("tensorboard", tmp_path, total=1, initial=0, every=1, bar=False)


def test_mixture_prints_per_source_counts(tmp_path):
    vids, imgs = tmp_path / "vids", tmp_path / "imgs"
    vids.mkdir()
    _write_video(vids / "a.mp4", 30)
    imgs.mkdir()
    for i in range(5):
        (imgs / f"{i}.png").write_bytes(_png_bytes(np.full((20, 20, 3), i, np.uint8)))
    lines: list[str] = []
    cfg = DataConfig(frames_dir=str(tmp_path / "frames"),
                     sources={"ego": SourceConfig(kind="video", root=str(vids), fps=0.5),
                              "inet": SourceConfig(kind="images", root=str(imgs))})
    ds, counts = build_mixture(cfg, 16, progress=False, echo=lines.append)
    assert counts == {"ego": 2, "inet": 5} and len(ds) == 7 and ds.sources.count("ego") == 2
    assert any(line.split()[:2] == ["ego", "2"] for line in lines) and any("total" in line and "7" in line for line in lines)


def test_sampler_resume_yields_same_items_as_uninterrupted(tmp_path):
    full = ResumableDistributedSampler(range(20), num_replicas=2, rank=1, seed=3)
    full.set_epoch(4)
    ref = list(full)
    part = ResumableDistributedSampler(range(20), num_replicas=2, rank=1, seed=3)
    part.set_epoch(4)
    part.start = 6
    assert list(part) == ref[6:] and len(part) == 4
    other = ResumableDistributedSampler(range(20), num_replicas=2, rank=0, seed=3)
    other.set_epoch(4)
    assert not set(i for i, _ in other) & set(i for i, _ in ref)  # ranks see disjoint shards
    imgs = tmp_path / "i"
    imgs.mkdir()
    (imgs / "x.png").write_bytes(_png_bytes(np.random.default_rng(0).integers(0, 255, (40, 40, 3), np.uint8)))
    ds = MAEImageDataset(list_images(imgs), img_size=16)
    assert torch.equal(ds[(0, 7)]["image"], ds[(0, 7)]["image"])  # augmentation fixed by the seed
    assert not torch.equal(ds[(0, 7)]["image"], ds[(0, 8)]["image"])


def test_sim_frames_are_varied_deterministic_and_cached(tmp_path):
    import tasks
    from mvp_tr.mae.sim_frames import render_sim_frames

    r = tasks.random_scene_renderer(size=48, seed=1)
    try:
        a, b = r.frame(0), r.frame(1)
        again = r.frame(0)
    finally:
        r.close()
    assert a.shape == (48, 48, 3) and a.dtype == np.uint8
    assert np.array_equal(a, again) and np.abs(a.astype(int) - b.astype(int)).mean() > 10
    folder = render_sim_frames(n=6, size=48, seed=1, out_dir=tmp_path / "sim", progress=False)
    files = list_images(folder)
    assert len(files) == 6 and json.loads((folder / "manifest.json").read_text())["done"] == 6
    np.testing.assert_array_equal(np.asarray(Image.open(files[0])).shape, (48, 48, 3))
    mtime = files[0].stat().st_mtime_ns
    render_sim_frames(n=6, size=48, seed=1, out_dir=tmp_path / "sim", progress=False)
    assert files[0].stat().st_mtime_ns == mtime  # cached, not re-rendered


def test_math_attention_equals_sdpa_forward_and_grads():
    from mvp_tr.mae.model import set_attention

    imgs = torch.randn(2, 3, 32, 32)
    noise = torch.rand(2, 16)
    out = {}
    for impl in ("sdpa", "math", "sdpa"):
        mae = set_attention(tiny_mae(), impl)
        loss, pred, _ = mae(imgs, noise=noise)
        loss.backward()
        out.setdefault(impl, []).append((loss.detach(), pred.detach(), mae.encoder.blocks[0].attn.qkv.weight.grad))
    (l_s, p_s, g_s), (l_m, p_m, g_m) = out["sdpa"][0], out["math"][0]
    torch.testing.assert_close(l_m, l_s, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(p_m, p_s, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(g_m, g_s, atol=1e-5, rtol=1e-4)
    assert torch.equal(out["sdpa"][1][0], l_s)  # switching back restores the fused path exactly
    with pytest.raises(ValueError, match="attention='flash'"):
        set_attention(tiny_mae(), "flash")
