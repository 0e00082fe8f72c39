"""The encoder zoo: every entry builds; each container format loads exactly; every loader is safe."""

from __future__ import annotations


import pytest
import timm
import torch
import torch.nn as nn

from encoders import Encoder, create_encoder, get_cfg, list_encoders
from encoders.registry import get_entry
from encoders.weights import fetch_published, published_cache_path
from mvp_tr.core.checkpoint import CheckpointError, atomic_save, save_state_dict_file, sha256_file

MEAN = torch.tensor((0.485, 0.456, 0.406)).view(1, 3, 1, 1)
STD = torch.tensor((0.229, 0.224, 0.225)).view(1, 3, 1, 1)


from tests.encoders.test_encoders import _imgs

pytestmark = pytest.mark.usefixtures("private_cache")


def test_every_entry_builds_random_and_maps_uint8_to_features():
    """Loop over list_encoders(). Entries that share one backbone (same builder, arch, input size and timm /
    open_clip model) are built once and the backbone is reused under each entry's own Encoder
    (preprocessing, feature mode); every backbone is still built and run with random weights."""
    shared: dict[tuple, nn.Module] = {}
    names = list_encoders()
    assert len(names) >= 25
    for name in names:
        entry = get_entry(name)
        cfg = entry.cfg
        key = (entry.build, cfg.arch, cfg.input_size, cfg.feature, str(cfg.params.get("timm_name")), cfg.trainable)
        if key not in shared:
            enc = create_encoder(name, precision="fp32")  # bf16 is tests/encoders/test_bf16.py's (emulated here: slow)
            shared[key] = enc.backbone
        else:
            enc = Encoder(shared[key], cfg, feature=cfg.feature, weights="random", weights_id="random-seed0",
                          weights_description="random init (seed 0)", trainable=cfg.trainable,
                          precision="fp32", feature_shape=(cfg.embed_dim,))
        x = _imgs(1, 40, 56)
        assert enc.preprocess(x).shape == (1, 3, cfg.input_size, cfg.input_size), name
        out = enc(x)
        assert out.shape == (1, cfg.embed_dim) and out.dtype == torch.float32, name
        assert torch.isfinite(out).all() and out.abs().sum() > 0, name
        assert enc.trainable == (cfg.family == "scratch"), name
    assert {"mae", "clip", "imagenet", "r3m", "vip", "vc1", "dinov2", "scratch"} == {get_cfg(n).family for n in names}


def test_family_defaults_are_the_paper_models():
    assert get_cfg("mae").name == "mae_vit_base.mvp_ego"
    assert get_cfg("clip").name == "clip_vit_b16.openai"
    # the paper's supervised baseline is ImageNet-1k; it was the 21k augreg model before (labels of 14M images)
    assert get_cfg("imagenet").name == get_cfg("sup_vit_base").name == "sup_vit_base.in1k"
    assert get_cfg("imagenet").params["timm_name"] == "vit_base_patch16_224.augreg_in1k"
    assert get_cfg("imagenet21k").name == "sup_vit_base.in21k" and not get_cfg("imagenet21k").paper
    assert get_cfg("r3m").name == "r3m_resnet50" and get_cfg("r3m").embed_dim == 2048
    assert get_cfg("scratch").name == "scratch_vit_base"
    mvp = [get_cfg(n) for n in ("mae_vit_small.mvp_hoi", "mae_vit_small.mvp_in", "sup_vit_small.mvp_in")]
    assert all(c.params["num_heads"] == 12 and c.md5_prefix for c in mvp)
    assert get_cfg("mae_vit_large_256.mvp_ego").md5_prefix == "5352b0"


# ------------------------------------------------------------------ CLIP (open_clip)
@pytest.fixture(scope="module")
def clip_ref():
    import open_clip

    torch.manual_seed(7)
    return open_clip.create_model("ViT-B-32", pretrained=None, force_quick_gelu=True).eval()


def test_clip_open_clip_checkpoint_equals_encode_image(tmp_path, clip_ref):
    path = tmp_path / "clip.safetensors"
    save_state_dict_file(clip_ref.state_dict(), path)  # full CLIP: visual.* + the text tower
    enc = create_encoder("clip_vit_b32.openai", weights=path, precision="fp32")
    pre = create_encoder("clip_vit_b32.openai", weights=path, precision="fp32", feature="pre")
    x = _imgs(2, 240, 320)
    with torch.no_grad():
        want = clip_ref.encode_image(enc.preprocess(x))  # [2, 512]
    got = enc(x)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
    p = pre(x)
    assert p.shape == (2, 768) and pre.embed_dim == 768 and enc.embed_dim == 512
    torch.testing.assert_close(p @ clip_ref.visual.proj, got, rtol=0, atol=1e-4)  # pre-projection @ proj == projected


def test_clip_preprocessing_matches_open_clip_transform(clip_ref):
    import open_clip
    from PIL import Image

    _, _, val = open_clip.create_model_and_transforms("ViT-B-32", pretrained=None)
    enc = create_encoder("clip_vit_b32.openai", precision="fp32")
    x = _imgs(1, 180, 300, seed=3)
    ref = val(Image.fromarray(x[0].permute(1, 2, 0).numpy()))  # PIL bicubic, centre crop, CLIP mean/std
    got = enc.preprocess(x)[0]
    assert got.shape == ref.shape == (3, 224, 224)
    assert (got - ref).abs().mean() < 0.02  # PIL vs antialiased torch bicubic differ by ~1/255 per pixel


def test_clip_bf16_weight_cast_within_1e2():
    x = _imgs(2, 224, 224)
    f32 = create_encoder("clip_vit_b32.openai", precision="fp32", seed=1)
    b16 = create_encoder("clip_vit_b32.openai", precision="bf16", seed=1)
    assert b16.cfg.bf16 == "cast" and next(b16.backbone.parameters()).dtype == torch.bfloat16
    a, b = f32(x), b16(x)
    assert b.dtype == torch.float32
    assert (a - b).norm() / a.norm() < 1e-2


# ------------------------------------------------------------------ R3M / VIP (torchvision ResNet)
def _tv_resnet(arch, seed, head=None):
    import torchvision

    torch.manual_seed(seed)
    net = getattr(torchvision.models, arch)(weights=None)
    net.fc = nn.Identity() if head is None else head
    return net.eval()


def test_r3m_container_equals_torchvision_resnet(tmp_path):
    ref = _tv_resnet("resnet18", 11)
    sd = {f"module.convnet.{k}": v for k, v in ref.state_dict().items()}
    sd["module.lang_enc.proj.weight"] = torch.randn(4, 4)
    sd["module.lang_rew.0.weight"] = torch.randn(4, 4)
    path = tmp_path / "model.pt"
    atomic_save({"r3m": sd, "global_step": 20000}, path)
    enc = create_encoder("r3m_resnet18", weights=path, precision="fp32")
    x = _imgs(2, 240, 320)
    pre = enc.preprocess(x)  # 0..255 float: R3M normalises inside
    assert pre.shape == (2, 3, 224, 224) and pre.max() > 200 and pre.min() >= 0
    with torch.no_grad():
        want = ref((pre / 255 - MEAN) / STD)
    torch.testing.assert_close(enc(x), want, rtol=0, atol=1e-5)
    sd["module.critic.w"] = torch.zeros(1)
    atomic_save({"r3m": sd}, path)
    with pytest.raises(CheckpointError, match=r"model\.pt has unexpected keys \['module.critic.w'\]"):
        create_encoder("r3m_resnet18", weights=path)
    atomic_save({"vip": sd}, tmp_path / "wrong.pt")
    with pytest.raises(CheckpointError, match=r"wrong\.pt has no 'r3m' entry"):
        create_encoder("r3m_resnet18", weights=tmp_path / "wrong.pt")


def test_vip_container_equals_torchvision_resnet(tmp_path):
    ref = _tv_resnet("resnet50", 12, head=nn.Linear(2048, 1024))
    path = tmp_path / "model.pt"
    atomic_save({"vip": {f"module.convnet.{k}": v for k, v in ref.state_dict().items()}}, path)
    enc = create_encoder("vip_resnet50", weights=path, precision="fp32")
    x = _imgs(1, 224, 224)
    with torch.no_grad():
        want = ref((x.float() / 255 - MEAN) / STD)
    torch.testing.assert_close(enc(x), want, rtol=0, atol=1e-5)
    assert enc.embed_dim == 1024


def test_frozen_resnet_batchnorm_stays_in_eval_finetune_trains():
    enc = create_encoder("r3m_resnet18", precision="fp32")
    bn = enc.backbone.convnet.bn1
    before = bn.running_mean.clone()
    enc.train()
    enc(_imgs(4))
    assert not bn.training and torch.equal(bn.running_mean, before)
    ft = create_encoder("r3m_resnet18", finetune=True)
    ft.train()
    ft(_imgs(4)).pow(2).mean().backward()
    assert ft.backbone.convnet.bn1.training and not torch.equal(ft.backbone.convnet.bn1.running_mean, before)
    assert ft.backbone.convnet.conv1.weight.grad.abs().sum() > 0


# ------------------------------------------------------------------ timm Hub formats
def test_imagenet_resnet_timm_safetensors_with_head(tmp_path, monkeypatch):
    torch.manual_seed(13)
    ref = timm.create_model("resnet50", pretrained=False).eval()  # with its 1000-class fc
    path = tmp_path / "model.safetensors"
    save_state_dict_file(ref.state_dict(), path)
    enc = create_encoder("sup_resnet50.tv_in1k", weights=path, precision="fp32")
    x = _imgs(1, 256, 256)
    with torch.no_grad():
        want = ref.forward_head(ref.forward_features(enc.preprocess(x)), pre_logits=True)
    torch.testing.assert_close(enc(x), want, rtol=0, atol=1e-5)
    assert enc.cfg.resize_size == 256 and enc.cfg.interpolation == "bilinear"  # timm's crop_pct 0.875
    # published, offline: a copy already in the Hugging Face cache (timm's own download) is reused
    snap = tmp_path / "hf" / "models--timm--resnet50.tv_in1k"
    (snap / "snapshots" / "0123abcd").mkdir(parents=True)
    (snap / "refs").mkdir()
    (snap / "refs" / "main").write_text("0123abcd")
    (snap / "snapshots" / "0123abcd" / "model.safetensors").write_bytes(path.read_bytes())
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    pub = create_encoder("sup_resnet50.tv_in1k", weights="published", precision="fp32")
    torch.testing.assert_close(pub(x), want, rtol=0, atol=1e-5)
    assert pub.weights_id == sha256_file(path) and published_cache_path(pub.cfg).exists()


def test_dinov2_518px_pos_embed_is_resampled_like_timm(tmp_path):
    from timm.models.vision_transformer import checkpoint_filter_fn

    torch.manual_seed(14)
    src = timm.create_model("vit_small_patch14_dinov2", pretrained=False, num_classes=0)  # 518 px: 37x37 grid
    assert src.pos_embed.shape == (1, 1370, 384)
    path = tmp_path / "model.safetensors"
    save_state_dict_file(src.state_dict(), path)
    enc = create_encoder("dinov2_vits14.lvd142m", weights=path, precision="fp32")
    ref = timm.create_model("vit_small_patch14_dinov2", pretrained=False, num_classes=0, img_size=224).eval()
    ref.load_state_dict(checkpoint_filter_fn(src.state_dict(), ref))
    x = _imgs(1, 224, 224)
    with torch.no_grad():
        torch.testing.assert_close(enc(x), ref.forward_features(enc.preprocess(x))[:, 0], rtol=0, atol=1e-5)


def test_vc1_entries_use_the_mae_container_and_eai_vc_preprocessing():
    """VC-1 files are MAE containers: same strict loader as the mae family (tested there on timm ViTs)."""
    from encoders.mae import load_vit

    for name, heads in (("vc1_vit_base", 12), ("vc1_vit_large", 16)):
        cfg, entry = get_cfg(name), get_entry(name)
        assert (cfg.resize, cfg.resize_size, cfg.interpolation, cfg.input_size) == ("shortest", 256, "bicubic", 224)
        assert entry.load is load_vit and cfg.container_key == "model" and cfg.params["num_heads"] == heads
        assert set(cfg.allow_unexpected) == {"decoder", "mask_token"} and cfg.feature == "cls"
    assert get_cfg("vc1").name == "vc1_vit_large"


# ------------------------------------------------------------------ safety of every loader
LOADERS = ["mae_vit_tiny", "sup_vit_small.mvp_in", "clip_rn50.openai", "sup_resnet50.tv_in1k", "r3m_resnet18",
           "vip_resnet50", "vc1_vit_base", "dinov2_vits14.lvd142m", "scratch_convnet"]


@pytest.mark.parametrize("name", LOADERS)
def test_every_loader_refuses_malicious_pickle_and_corrupt_files(tmp_path, name, malicious):
    key = get_cfg(name).container_key or "model"
    evil = tmp_path / "evil.pth"
    torch.save({key: {"w": malicious.payload}}, evil)
    with pytest.raises(CheckpointError, match=r"evil\.pth.*refused for safety"):
        create_encoder(name, weights=evil)
    assert not malicious.fired
    good = tmp_path / "good.pth"
    atomic_save({key: {"w": torch.zeros(3)}}, good)
    (tmp_path / "trunc.pth").write_bytes(good.read_bytes()[:-1])
    (tmp_path / "empty.pth").write_bytes(b"")
    for bad in ("trunc.pth", "empty.pth"):
        with pytest.raises(CheckpointError, match=bad):
            create_encoder(name, weights=tmp_path / bad)


@pytest.mark.parametrize("name", ["clip", "imagenet", "r3m", "vip", "vc1", "dinov2", "sup_vit_small.mvp_in"])
def test_published_offline_fails_at_once(name, no_network):
    cfg = get_cfg(name)
    with pytest.raises(CheckpointError) as e:
        create_encoder(name, weights="published")
    assert no_network == []  # failed at once: no connection was even attempted
    assert cfg.file in str(e.value) and cfg.url in str(e.value) and str(published_cache_path(cfg)) in str(e.value)


def test_download_records_sha256_on_first_use_and_rejects_altered_file(tmp_path, monkeypatch):
    """R3M publishes no hash: the first verified download records one; an altered copy is refused and deleted."""
    monkeypatch.delenv("HF_HUB_OFFLINE")
    ref = _tv_resnet("resnet18", 15)
    src = tmp_path / "r3m_18.pt"
    atomic_save({"r3m": {f"module.convnet.{k}": v for k, v in ref.state_dict().items()}}, src)
    cfg = get_cfg("r3m_resnet18").replace(url=src.as_uri())
    dest = fetch_published(cfg)
    assert dest == published_cache_path(cfg) and sha256_file(dest) == sha256_file(src)
    enc = create_encoder("r3m_resnet18", weights="published", precision="fp32")  # now cached and recorded
    assert enc.weights_id == sha256_file(src) and enc.weights_description.startswith("published")
    data = bytearray(dest.read_bytes())
    data[len(data) // 2] ^= 0xFF
    dest.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=rf"{cfg.file}.*sha256"):
        create_encoder("r3m_resnet18", weights="published")
    assert not dest.exists()


# ----------------------------------------------------------------------------- Hub revisions pinned
_COMMIT_A, _COMMIT_B = "a" * 40, "b" * 40


def _hub_server(payload: bytes, commit: str):
    """A local stand-in for the Hub's ``resolve`` endpoint: any path returns ``payload`` with the
    ``X-Repo-Commit`` header the Hub sends; the requested paths are kept in ``server.paths``."""
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (http.server's name)
            self.server.paths.append(self.path)
            self.send_response(200)
            self.send_header("Content-Length", str(len(payload)))
            self.send_header("X-Repo-Commit", commit)
            self.end_headers()
            self.wfile.write(payload)

        def log_message(self, *args):
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.paths = []
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def test_hub_download_pins_the_commit_it_came_from(monkeypatch):
    from encoders.weights import pinned_revision, published_url

    monkeypatch.delenv("HF_HUB_OFFLINE")
    server = _hub_server(b"weights v1", _COMMIT_A)
    try:
        base = f"http://127.0.0.1:{server.server_address[1]}"
        cfg = get_cfg("imagenet").replace(file="s8-pin.safetensors",
                                          url=f"{base}/timm/vit/resolve/main/model.safetensors")
        assert pinned_revision(cfg) is None and published_url(cfg, pinned_revision(cfg)) == cfg.url
        dest = fetch_published(cfg)
        assert dest.read_bytes() == b"weights v1" and server.paths == ["/timm/vit/resolve/main/model.safetensors"]
        assert pinned_revision(cfg) == _COMMIT_A  # recorded from the X-Repo-Commit header
        dest.unlink()
        fetch_published(cfg)  # a re-download asks for the pinned commit, not the moving main branch
        assert server.paths[-1] == f"/timm/vit/resolve/{_COMMIT_A}/model.safetensors"
    finally:
        server.shutdown()


def test_offline_load_uses_the_pinned_snapshot_of_the_hf_cache(tmp_path, monkeypatch):
    cfg = get_cfg("imagenet")
    hub, fname = cfg.params["hf_hub"], cfg.params["hf_file"]
    repo = tmp_path / "hf" / f"models--{hub.replace('/', '--')}"
    for commit, data in ((_COMMIT_A, b"pinned snapshot"), (_COMMIT_B, b"newer main")):
        (repo / "snapshots" / commit).mkdir(parents=True)
        (repo / "snapshots" / commit / fname).write_bytes(data)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(_COMMIT_B)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))  # HF_HUB_OFFLINE=1 (conftest): no network
    pinned = cfg.replace(file="s8-snapshot-pinned.safetensors", params={**cfg.params, "hf_revision": _COMMIT_A})
    assert fetch_published(pinned).read_bytes() == b"pinned snapshot"
    unpinned = cfg.replace(file="s8-snapshot-main.safetensors")
    assert fetch_published(unpinned).read_bytes() == b"newer main"
    with pytest.raises(ValueError, match="40-hex"):
        fetch_published(cfg.replace(file="s8-bad.safetensors", params={**cfg.params, "hf_revision": "main"}))
