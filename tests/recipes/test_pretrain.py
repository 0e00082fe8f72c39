"""MAE recipe end to end: Hydra overrides, export into the encoder zoo, 2-process CPU DDP."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from mvp_tr.core.checkpoint import load_state_dict_file, safe_load
from mvp_tr.mae.data import DataConfig
from mvp_tr.mae.config import PretrainConfig, resolve_amp
from mvp_tr.mae.engine import pretrain
from mvp_tr.mae.model import MAEConfig
from mvp_tr.mae.recon import normalise
from tests import ROOT as REPO

CONF = REPO / "recipes" / "conf" / "pretrain"
TINY_OVERRIDES = ["model.arch=custom", "model.img_size=32", "model.patch_size=8", "model.embed_dim=32",
                  "model.depth=2", "model.num_heads=2", "model.decoder_embed_dim=32", "model.decoder_depth=1",
                  "model.decoder_num_heads=2"]


def run_env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


@pytest.mark.parametrize("model", ["vit_tiny_sim", "vit_tiny", "vit_small", "vit_base", "vit_large", "vit_large_256"])
@pytest.mark.parametrize("data", ["sim", "folder", "ego"])
def test_every_config_group_composes_and_validates(model, data):
    from hydra import compose, initialize_config_dir

    from recipes.pretrain import to_config

    extra = {"folder": ["data.root=/x"], "ego": ["data.base=/datasets"], "sim": []}[data]
    with initialize_config_dir(version_base=None, config_dir=str(CONF)):
        cfg = to_config(compose("pretrain", overrides=[f"model={model}", f"data={data}", *extra]))
    assert isinstance(cfg, PretrainConfig) and cfg.model.arch == model.replace("_sim", "")
    assert cfg.model.img_size == {"vit_tiny_sim": 112, "vit_large_256": 256}.get(model, 224)
    assert (cfg.model.decoder_embed_dim, cfg.model.decoder_depth) == ((256, 2) if model == "vit_tiny_sim" else (512, 8))
    if data == "ego":
        assert cfg.data.sources["ego4d"].fps == 0.2 and cfg.data.sources["epic_kitchens"].fps == 1.0
        assert cfg.data.sources["something_something"].fps == 0.3
        assert cfg.data.sources["imagenet"].root == "/datasets/imagenet/train" and "100doh" in cfg.data.sources


def test_sim_default_is_small_and_recorded():
    from hydra import compose, initialize_config_dir

    from recipes.pretrain import to_config

    from mvp_tr.mae.config import mae_sim_config

    with initialize_config_dir(version_base=None, config_dir=str(CONF)):
        cfg = to_config(compose("pretrain"))
        general = to_config(compose("pretrain", overrides=["data=folder", "data.root=/x"]))
    assert cfg == mae_sim_config()  # the yaml and mae_sim_path() build the same run
    assert cfg.data.root is None and cfg.model.img_size == 112 and cfg.model.decoder_depth == 2
    assert cfg.time_limit_min == 9.0 and general.time_limit_min is None and general.blr == 1.5e-4


def test_recipe_with_required_overrides_exports_loadable_encoder(tmp_path, image_folder):
    """The issue's override set on a ViT-tiny at 224 px, then create_encoder / timm load it strictly."""
    pytest.importorskip("encoders.mae", reason="encoders/ (the mae family) is not in this tree yet")
    from encoders import create_encoder

    data = image_folder(tmp_path / "imgs", 4, size=(230, 240), ext="jpg")
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "recipes.pretrain", "model=vit_tiny", f"data.root={data}", "epochs=1", "batch_size=2",
           "seed=0", "checkpoint_every=1", "resume=auto", f"hydra.run.dir={run}", "data.num_workers=0",
           "model.decoder_embed_dim=64", "model.decoder_depth=1", "model.decoder_num_heads=2", "amp=fp32",
           "progress=false", "vis_images=2"]
    p = subprocess.run(cmd, cwd=tmp_path, env=run_env(), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.strip().splitlines()[-1] == str(run)  # the run dir is printed last
    enc_path = run / "encoder.pth"
    assert enc_path.exists() and enc_path.with_suffix(".safetensors").exists()
    assert (run / "recon" / "final.png").exists() and (run / "logs" / "mae" / "scalars" / "loss.csv").exists()
    assert [c.name for c in (run / "checkpoints").iterdir()] and safe_load(enc_path)["meta"]["img_size"] == 224
    ckpt = sorted((run / "checkpoints").glob("checkpoint-*.pth"))[-1]
    state = safe_load(ckpt)
    assert state["step"] == 2 and state["config"]["batch_size"] == 2

    # the trained encoder (from the final training checkpoint) vs the reloaded one
    from mvp_tr.mae.model import MaskedAutoencoder

    mae = MaskedAutoencoder(MAEConfig(arch="vit_tiny", decoder_embed_dim=64, decoder_depth=1, decoder_num_heads=2))
    mae.load_state_dict(state["model"])
    mae.eval()
    x = torch.from_numpy(np.random.default_rng(2).integers(0, 255, (3, 3, 224, 224), dtype=np.uint8))
    with torch.no_grad():
        want = mae.encoder(normalise(x))  # [3, 192] CLS after the final LayerNorm
    for path in (enc_path, enc_path.with_suffix(".safetensors")):
        enc = create_encoder("mae_vit_tiny", weights=path, precision="fp32")
        got = enc(x)
        assert got.shape == (3, 192)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert enc.weights_description.endswith("pretrained here on 4 frames (folder 4), 1 epochs")
    import timm

    vit = timm.create_model("vit_tiny_patch16_224", pretrained=False, num_classes=0)
    vit.load_state_dict(load_state_dict_file(enc_path), strict=True)  # timm loads it 1:1
    with torch.no_grad():
        torch.testing.assert_close(vit.eval()(normalise(x)), want, atol=1e-5, rtol=1e-5)


def test_small_input_export_records_img_size_and_pos_embed(tmp_path, image_folder):
    data = image_folder(tmp_path / "imgs", 8, ext="jpg")
    cfg = PretrainConfig(model=MAEConfig(arch="custom", img_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2,
                                         decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2),
                         data=DataConfig(root=str(data), num_workers=0), epochs=2, batch_size=4, amp="fp32",
                         logger="none", progress=False, vis_images=0)
    res = pretrain(cfg, tmp_path / "run", echo=lambda *_: None)
    meta = safe_load(res["encoder"])["meta"]
    assert meta["img_size"] == 32 and meta["pos_embed_shape"] == [1, 17, 32] and meta["epochs"] == 2
    assert meta["description"] == "pretrained here on 8 frames (folder 8), 2 epochs"
    sd = load_state_dict_file(res["encoder"])
    assert tuple(sd["pos_embed"].shape) == (1, 17, 32) and not any(k.startswith("decoder") for k in sd)


def test_reconstruction_picture_is_seeded_and_leaves_the_rng_alone(tmp_path):
    from mvp_tr.mae.model import MaskedAutoencoder
    from mvp_tr.mae.recon import save_reconstruction

    torch.manual_seed(0)
    mae = MaskedAutoencoder(MAEConfig(arch="custom", img_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2,
                                      decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2))
    imgs = torch.from_numpy(np.random.default_rng(4).integers(0, 255, (3, 3, 32, 32), dtype=np.uint8))
    rng = torch.get_rng_state()
    a, b, c = (save_reconstruction(mae, imgs, tmp_path / f"{n}.png", seed=s) for n, s in (("a", 1), ("b", 1), ("c", 2)))
    assert a.read_bytes() == b.read_bytes() != c.read_bytes()  # the seed alone picks the mask
    assert torch.equal(torch.get_rng_state(), rng) and mae.training
    grid = np.asarray(Image.open(a).convert("RGB"))  # rows: originals / masked / reconstructions, 2 px padding
    assert grid.shape == (3 * 34 + 2, 3 * 34 + 2, 3)
    tile = lambda r, i: grid[2 + 34 * r: 34 * (r + 1), 2 + 34 * i: 34 * (i + 1)]  # noqa: E731  [32, 32, 3]
    for i in range(3):
        np.testing.assert_array_equal(tile(0, i), imgs[i].permute(1, 2, 0).numpy())
        grey = (tile(1, i).reshape(4, 8, 4, 8, 3) == 128).all(axis=(1, 3, 4))  # masked 8x8 patches are flat grey
        assert grey.sum() == 12  # mask_ratio 0.75 of 16 patches


def test_ddp_two_cpu_processes(tmp_path, image_folder):
    data = image_folder(tmp_path / "imgs", 16, ext="jpg")
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m",
           "recipes.pretrain", *TINY_OVERRIDES, f"data.root={data}", "data.num_workers=0", "epochs=2",
           "batch_size=2", "checkpoint_every=2", f"hydra.run.dir={run}", "progress=false", "vis_images=0",
           "hydra.output_subdir=null", "hydra/job_logging=disabled", "hydra/hydra_logging=disabled"]
    p = subprocess.run(cmd, cwd=tmp_path, env=run_env(), capture_output=True, text=True, timeout=300)
    # torchrun's summary ends stderr; the rank's own error (a gloo exception, a traceback) comes before it
    why = [ln for ln in p.stderr.splitlines() if any(w in ln for w in ("Error", "error:", "what()", "terminate", "Traceback"))]
    assert p.returncode == 0, (p.stdout[-2000:], why[:30], p.stderr[-3000:])
    amp = resolve_amp("auto", torch.device("cpu"))  # the default amp: bf16 autocast under DDP where the CPU has it
    assert f"2 process(es), effective batch 4, lr 2.34e-05, {amp}, math attention" in p.stdout, p.stdout[-2000:]
    ckpts = sorted((run / "checkpoints").glob("checkpoint-*.pth"))
    state = safe_load(ckpts[-1])
    # 16 images over 2 ranks, batch 2 per rank -> 4 steps per epoch, 2 epochs
    assert state["step"] == 8 and state["config"]["world_size"] == 2 and state["config"]["effective_batch"] == 4
    assert len(state["rng"]) == 2 and not torch.equal(state["rng"][0]["torch"], state["rng"][1]["torch"])
    assert (run / "encoder.pth").exists()
    # resume=auto under torchrun with nothing left to do keeps the same final weights
    p2 = subprocess.run(cmd, cwd=tmp_path, env=run_env(), capture_output=True, text=True, timeout=300)
    assert p2.returncode == 0, p2.stderr[-3000:]
    assert "resumed from" in p2.stdout and "step 8" in p2.stdout


def test_mae_sim_path_builds_once_and_caches(monkeypatch):
    import mvp_tr.mae.sim as mae_pkg
    import mvp_tr.mae.engine as engine

    tiny = PretrainConfig(model=MAEConfig(arch="custom", img_size=32, patch_size=8, embed_dim=32, depth=1,
                                          num_heads=2, decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2),
                          data=DataConfig(sim_frames=8, sim_size=32, num_workers=0), epochs=1, batch_size=4,
                          amp="fp32", logger="none", progress=False, vis_images=0)
    monkeypatch.setattr(mae_pkg, "_mae_sim_config", lambda: tiny)
    path = mae_pkg.mae_sim_path(progress=False)
    assert path.parent == Path(os.environ["MVP_TR_HOME"]) / "pretrained" and path.name.startswith("mae_custom_sim32_")
    meta = safe_load(path)["meta"]
    assert meta["description"] == "pretrained here on 8 sim frames, 1 epochs" and meta["frames"] == 8
    assert path.with_suffix(".safetensors").exists()

    def no_rebuild(*a, **k):
        raise AssertionError("the cached encoder must not be rebuilt")

    monkeypatch.setattr(engine, "pretrain", no_rebuild)
    assert mae_pkg.mae_sim_path(progress=False) == path


def test_small_input_vit_tiny_export_loads_into_mae_vit_tiny_at_its_size(tmp_path, image_folder):
    """The sim default's shape (ViT-tiny/16 at 112 px): create_encoder builds it at the declared size."""
    pytest.importorskip("encoders.mae", reason="encoders/ (the mae family) is not in this tree yet")
    from encoders import create_encoder
    from mvp_tr.mae.config import mae_sim_model_config
    from mvp_tr.mae.model import MaskedAutoencoder

    data = image_folder(tmp_path / "imgs", 8, size=(120, 128), ext="jpg")
    model = mae_sim_model_config()
    cfg = PretrainConfig(model=model, data=DataConfig(root=str(data), num_workers=0), epochs=1, batch_size=4,
                         amp="fp32", logger="none", progress=False, vis_images=0)
    res = pretrain(cfg, tmp_path / "run", echo=lambda *_: None)
    state = safe_load(sorted((tmp_path / "run" / "checkpoints").glob("*.pth"))[-1])
    mae = MaskedAutoencoder(model)
    mae.load_state_dict(state["model"])
    x = torch.from_numpy(np.random.default_rng(3).integers(0, 255, (2, 3, 112, 112), dtype=np.uint8))
    with torch.no_grad():
        want = mae.eval().encoder(normalise(x))
    enc = create_encoder("mae_vit_tiny", weights=res["encoder"], precision="fp32")
    assert enc.cfg.input_size == 112
    torch.testing.assert_close(enc(x), want, atol=1e-5, rtol=1e-5)


def test_bf16_loss_curve_follows_fp32(tmp_path, image_folder):
    # "the loss curve matching fp32 within noise": bf16 autocast against fp32, same seed, data and schedule
    data = image_folder(tmp_path / "imgs", 64, size=(32, 32), ext="jpg")
    curves = {}
    for amp in ("fp32", "bf16"):
        cfg = PretrainConfig(model=MAEConfig(arch="custom", img_size=32, patch_size=8, embed_dim=64, depth=2,
                                             num_heads=4, decoder_embed_dim=64, decoder_depth=1, decoder_num_heads=4),
                             data=DataConfig(root=str(data), num_workers=0), epochs=4, batch_size=16, blr=1e-2,
                             warmup_epochs=1.0, amp=amp, logger="none", progress=False, vis_images=0, export=False,
                             threads=1)
        res = pretrain(cfg, tmp_path / amp, echo=lambda *_: None)
        curves[amp] = np.array([v for _, v in res["losses"]])
    ref, b16 = curves["fp32"], curves["bf16"]
    assert len(ref) == 16 and ref[-4:].mean() < ref[:4].mean() - 0.05  # it does learn
    assert np.abs(b16 - ref).max() < 1e-2, (b16, ref)  # measured 3e-4
    assert not np.array_equal(b16, ref)  # bf16 did run
