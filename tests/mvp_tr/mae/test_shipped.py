"""The sim MAE's shipped build: installed only when it is the build of the configuration
asked for and its bytes match the record; the shipped record matches today's sim default."""

import json

import pytest
import torch

from mvp_tr.core.checkpoint import safe_load, save_state_dict_file, sha256_file
from mvp_tr.mae import sim as shipped  # the shipped build is read and installed by mvp_tr.mae.sim
from mvp_tr.mae.sim import mae_sim_file


def _ship(folder, tag, *, sha=None):
    folder.mkdir(parents=True, exist_ok=True)
    sd = {"cls_token": torch.arange(6, dtype=torch.float32).reshape(1, 1, 6)}
    meta = {"description": "pretrained here on 8 sim frames, 1 epochs", "epochs": 1, "steps": 2}
    path = save_state_dict_file(sd, folder / "mae_sim.safetensors", key=None, metadata={"meta": json.dumps(meta)})
    (folder / "mae_sim.json").write_text(json.dumps({"config_tag": tag, "sha256": sha or sha256_file(path),
                                                      "command": "python -m mvp_tr.mae.shipped --rebuild",
                                                      "date": "2026-12-23", "machine": "test"}))
    return sd, meta


def test_installs_the_shipped_build_of_the_configuration_asked_for(tmp_path, monkeypatch):
    monkeypatch.setattr(shipped, "SHIPPED_DIR", tmp_path / "shipped")
    monkeypatch.delenv("MVP_TR_BUILD_MAE_SIM", raising=False)
    sd, meta = _ship(tmp_path / "shipped", "abc123")
    dest = tmp_path / "cache" / "mae_vit_tiny_sim112_abc123.pth"
    assert shipped.install_shipped(dest)
    ck = safe_load(dest)
    assert torch.equal(ck["model"]["cls_token"], sd["cls_token"]) and ck["meta"] == meta
    assert sha256_file(dest.with_suffix(".safetensors")) == sha256_file(tmp_path / "shipped" / "mae_sim.safetensors")


def test_another_configuration_a_bad_hash_or_the_switch_build_instead(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(shipped, "SHIPPED_DIR", tmp_path / "shipped")
    monkeypatch.delenv("MVP_TR_BUILD_MAE_SIM", raising=False)
    _ship(tmp_path / "shipped", "abc123")
    assert not shipped.install_shipped(tmp_path / "mae_vit_tiny_sim112_other.pth")  # another config's hash
    monkeypatch.setenv("MVP_TR_BUILD_MAE_SIM", "1")
    assert not shipped.install_shipped(tmp_path / "mae_vit_tiny_sim112_abc123.pth")
    monkeypatch.delenv("MVP_TR_BUILD_MAE_SIM")
    _ship(tmp_path / "shipped", "abc123", sha="0" * 64)  # the bytes do not match the record
    assert not shipped.install_shipped(tmp_path / "mae_vit_tiny_sim112_abc123.pth")
    assert "does not match its recorded sha256" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.pth")) and not list(tmp_path.glob("*.safetensors"))


def test_the_shipped_build_is_of_todays_sim_default():
    rec = shipped.shipped_record()
    if rec is None:
        pytest.skip("this checkout ships no sim MAE build (mvp_tr/mae/shipped/): python -m mvp_tr.mae.shipped --rebuild writes it")
    dest = mae_sim_file()
    assert rec["config_tag"] == dest.stem.rpartition("_")[2], (
        "the sim default changed since the shipped build: run python -m mvp_tr.mae.shipped --rebuild")
    assert sha256_file(shipped.SHIPPED_DIR / "mae_sim.safetensors") == rec["sha256"]


def test_the_default_first_use_installs_the_shipped_build_without_building(tmp_path, monkeypatch):
    import mvp_tr.mae.sim as mae_pkg
    import mvp_tr.mae.engine as engine

    rec = shipped.shipped_record()
    if rec is None:
        pytest.skip("this checkout ships no sim MAE build (mvp_tr/mae/shipped/): python -m mvp_tr.mae.shipped --rebuild writes it")
    monkeypatch.setenv("MVP_TR_HOME", str(tmp_path))
    monkeypatch.delenv("MVP_TR_BUILD_MAE_SIM", raising=False)

    def no_build(*a, **k):
        raise AssertionError("the shipped build must be installed, not rebuilt")

    monkeypatch.setattr(engine, "pretrain", no_build)
    path = mae_pkg.mae_sim_path(progress=False)
    assert path.parent == tmp_path / "pretrained" and mae_pkg.mae_sim_info()["finished"]
    assert sha256_file(path.with_suffix(".safetensors")) == rec["sha256"]
    from encoders import create_encoder

    enc = create_encoder("mae_vit_tiny_112", weights=str(path))
    assert enc.weights_id == rec["sha256"] and enc.embed_dim == 192
