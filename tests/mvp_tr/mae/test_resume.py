"""Checkpoints and resume of MAE pre-training: kill -9 and resume, a kill during a checkpoint write, a
non-finite loss, corrupt checkpoints, changed settings, a failed save (CPU, deterministic)."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from mvp_tr.core.checkpoint import CheckpointError, safe_load
from mvp_tr.mae.checkpoints import CheckpointManager, ResumeConfigWarning
from mvp_tr.mae.data import DataConfig
from mvp_tr.mae.engine import NonFiniteLossError, pretrain
from mvp_tr.mae.config import PretrainConfig
from mvp_tr.mae.model import MAEConfig, MaskedAutoencoder
from tests import ROOT as REPO, sigkill_when

TINY = dict(arch="custom", img_size=32, patch_size=8, embed_dim=32, depth=2, num_heads=2,
            decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2)


def tiny_cfg(data_root: Path, **kw) -> PretrainConfig:
    # 24 images / batch 4 = 6 batches per epoch, accum 2 -> 3 steps per epoch, 3 epochs -> 9 steps
    base = dict(model=MAEConfig(**TINY), data=DataConfig(root=str(data_root), num_workers=0), epochs=3,
                batch_size=4, accum_iter=2, amp="fp32", deterministic=True, threads=1, logger="none",
                progress=False, vis_images=0, checkpoint_every=2, warmup_epochs=1.0, blr=1e-2)
    base.update(kw)
    return PretrainConfig(**base)


@pytest.fixture()
def det_torch():
    """tiny_cfg's deterministic mode and single thread hold only while pretrain runs: the test leaves them as found."""
    before = (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled())
    yield
    assert (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()) == before


def process_state() -> dict:
    return {"threads": torch.get_num_threads(), "deterministic": torch.are_deterministic_algorithms_enabled(),
            "torch": torch.get_rng_state(), "numpy": np.random.get_state()[1].copy(), "python": random.getstate()}


def assert_same_state(got: dict, want: dict) -> None:
    assert (got["threads"], got["deterministic"], got["python"]) == (want["threads"], want["deterministic"],
                                                                      want["python"])
    assert torch.equal(got["torch"], want["torch"]) and np.array_equal(got["numpy"], want["numpy"])


def quiet(*_):
    pass


CHILD = textwrap.dedent("""
    import os, signal, sys, json
    from pathlib import Path
    from mvp_tr.mae.data import DataConfig
    from mvp_tr.mae.engine import PretrainConfig, pretrain
    from mvp_tr.mae.model import MAEConfig
    data, run, kw, kill_at = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), int(sys.argv[4])
    model = MAEConfig(**kw.pop("model"))
    cfg = PretrainConfig(model=model, data=DataConfig(root=data, num_workers=kw.pop("num_workers")), **kw)
    def die(ev):
        if ev["step"] == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
    pretrain(cfg, run, callbacks=[die], echo=lambda *_: None)
""")


def run_child_killed(data: Path, run: Path, cfg_kw: dict, kill_at: int) -> None:
    import json

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.run([sys.executable, "-c", CHILD, str(data), str(run), json.dumps(cfg_kw), str(kill_at)],
                       env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == -signal.SIGKILL, p.stderr[-2000:]


@pytest.mark.parametrize("checkpoint_every,kill_at,num_workers,amp", [(2, 5, 0, "fp32"), (3, 5, 1, "fp32"),
                                                                      (2, 5, 0, "auto")],
                         ids=["mid_epoch", "epoch_boundary", "mid_epoch_amp_auto"])
def test_sigkill_then_resume_equals_uninterrupted(tmp_path, det_torch, checkpoint_every, kill_at, num_workers, amp, image_folder):
    # amp=auto is bf16 autocast on a CPU with AMX / AVX512-BF16 (the recipe's default there), else fp32
    data = image_folder(tmp_path / "imgs")
    kw = dict(checkpoint_every=checkpoint_every, amp=amp)
    ref = pretrain(tiny_cfg(data, **kw, data=DataConfig(root=str(data), num_workers=num_workers)),
                   tmp_path / "ref", echo=quiet)
    assert ref["steps"] == 9 and ref["epochs"] == 3
    child_kw = dict(kw, model=TINY, num_workers=num_workers, epochs=3, batch_size=4, accum_iter=2,
                    deterministic=True, threads=1, logger="none", progress=False, vis_images=0, blr=1e-2,
                    warmup_epochs=1.0)
    run = tmp_path / "killed"
    run_child_killed(data, run, child_kw, kill_at)
    ckpts = CheckpointManager(run / "checkpoints").list()
    last = (kill_at - 1) // checkpoint_every * checkpoint_every
    assert ckpts[-1].name == f"checkpoint-{last:08d}.pth" and not (run / "encoder.pth").exists()
    state = safe_load(ckpts[-1])
    # mid_epoch: step 4 = epoch 1, batch 2 of 6; epoch_boundary: step 3 = epoch 1, batch 0
    assert (state["epoch"], state["batch_in_epoch"]) == ((1, 2) if checkpoint_every == 2 else (1, 0))
    res = pretrain(tiny_cfg(data, **kw, data=DataConfig(root=str(data), num_workers=num_workers)), run, echo=quiet)
    assert res["resumed_from"] == ckpts[-1] and res["steps"] == 9
    a = safe_load(tmp_path / "ref" / "checkpoints" / "checkpoint-00000009.pth")["model"]
    b = safe_load(run / "checkpoints" / "checkpoint-00000009.pth")["model"]
    diff = max((a[k] - b[k]).abs().max().item() for k in a)
    assert diff <= 1e-6
    assert [s for s, _ in res["losses"]] == list(range(last + 1, 10))
    np.testing.assert_allclose([v for _, v in res["losses"]], [v for s, v in ref["losses"] if s > last],
                               rtol=0, atol=1e-7)
    torch.manual_seed(0)  # pretrain's own init seed: training did move the weights away from it
    fresh = MaskedAutoencoder(MAEConfig(**TINY)).state_dict()
    assert max((a[k] - fresh[k]).abs().max().item() for k in a) > 1e-3


def test_pretrain_gives_back_threads_determinism_and_rng(tmp_path, monkeypatch, image_folder):
    """No hidden process state: one thread, deterministic algorithms and the seeded RNGs last only while
    pretrain runs (fresh, resumed or failing); glibc's allocator setting is the recipes' entry points' job."""
    import mvp_tr.core.runtime as runtime

    monkeypatch.setattr(runtime, "_kept", None)  # keep_freed_memory() not applied in this process
    data = image_folder(tmp_path / "imgs")
    inside = set()

    def record(ev):
        inside.add((torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()))

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        torch.manual_seed(321), np.random.seed(321), random.seed(321)
        before = process_state()
        pretrain(tiny_cfg(data, max_steps=2), tmp_path / "run", callbacks=[record], echo=quiet)  # seeds init, masking
        assert_same_state(process_state(), before)
        res = pretrain(tiny_cfg(data, max_steps=4), tmp_path / "run", callbacks=[record], echo=quiet)
        assert res["resumed_from"] is not None  # resuming set every RNG from the checkpoint
        assert_same_state(process_state(), before)
        assert inside == {(1, True)}
        real = MaskedAutoencoder.forward_loss
        monkeypatch.setattr(MaskedAutoencoder, "forward_loss", lambda self, *a: real(self, *a) * float("nan"))
        with pytest.raises(NonFiniteLossError):
            pretrain(tiny_cfg(data), tmp_path / "nan", echo=quiet)
        assert_same_state(process_state(), before)
        with pytest.raises(ValueError, match="do not fill one step"):
            pretrain(tiny_cfg(data, batch_size=64), tmp_path / "big", echo=quiet)  # fails in setup
        assert_same_state(process_state(), before)
        assert runtime._kept is None
    finally:
        torch.set_num_threads(threads)


SLOW_SAVE = textwrap.dedent("""
    import os, sys, time
    from pathlib import Path
    import mvp_tr.core.checkpoint as ck
    from mvp_tr.mae.checkpoints import CheckpointManager
    from mvp_tr.core.checkpoint import safe_load
    run = Path(sys.argv[1])
    m = CheckpointManager(run / "checkpoints", keep=3)
    state = safe_load(m.latest())
    def slow(fd, data, **kw):  # the serialized checkpoint, killed half written to its temporary file
        os.write(fd, bytes(data[:len(data) // 2]))
        (run / "writing").write_text("now")
        time.sleep(120)
    ck.write_reserved = slow
    state["step"] = 99
    m.save(state, 99)
""")


def test_sigkill_during_checkpoint_write_keeps_previous(tmp_path, det_torch, image_folder):
    data = image_folder(tmp_path / "imgs")
    run = tmp_path / "run"
    pretrain(tiny_cfg(data, max_steps=4), run, echo=quiet)
    before = CheckpointManager(run / "checkpoints").list()
    assert [p.name for p in before] == ["checkpoint-00000002.pth", "checkpoint-00000004.pth"]
    sigkill_when(SLOW_SAVE, run, ready=(run / "writing").exists, what="the checkpoint write", timeout=120)
    tmp_files = [p.name for p in (run / "checkpoints").iterdir() if p.name.endswith(".tmp")]
    assert tmp_files, "the interrupted write should have left its temporary file"
    manager = CheckpointManager(run / "checkpoints")
    assert manager.list() == before  # the partial file is never a candidate
    path, state = manager.resolve("auto", warn=quiet)
    assert path == before[-1] and state["step"] == 4
    res = pretrain(tiny_cfg(data), run, echo=quiet)  # resume succeeds and finishes
    assert res["resumed_from"] == before[-1] and res["steps"] == 9 and len(manager.list()) >= 2


def test_nonfinite_loss_skips_step_and_stops_without_nan_checkpoint(tmp_path, det_torch, monkeypatch, image_folder):
    data = image_folder(tmp_path / "imgs")
    real = MaskedAutoencoder.forward_loss
    calls = {"n": 0}

    def poisoned(self, imgs, pred, mask):
        calls["n"] += 1
        loss = real(self, imgs, pred, mask)
        return loss * float("nan") if calls["n"] == 5 else loss  # 5th micro-batch = step 3

    monkeypatch.setattr(MaskedAutoencoder, "forward_loss", poisoned)
    snaps = {}

    def snap(ev):
        snaps[ev["step"]] = ({k: v.clone() for k, v in ev["model"].state_dict().items()}, ev["skipped_step"])

    run = tmp_path / "stop"
    with pytest.raises(NonFiniteLossError, match="non-finite at step 3.*not applied"):
        pretrain(tiny_cfg(data, checkpoint_every=1), run, callbacks=[snap], echo=quiet)
    files = CheckpointManager(run / "checkpoints").list()
    assert [p.name for p in files] == ["checkpoint-00000001.pth", "checkpoint-00000002.pth"]
    for p in files:
        assert all(torch.isfinite(t).all() for t in safe_load(p)["model"].values() if t.is_floating_point())
    w2, w3 = snaps[2][0], snaps[3][0]
    assert snaps[3][1] and all(torch.equal(w2[k], w3[k]) for k in w2)  # step 3 not applied
    # with a tolerance the run skips the bad step, counts it and carries on
    calls["n"] = 0
    snaps.clear()
    res = pretrain(tiny_cfg(data, nonfinite_tolerance=1, checkpoint_every=100), tmp_path / "skip",
                   callbacks=[snap], echo=quiet)
    assert res["steps"] == 9 and [s for s, (_, sk) in snaps.items() if sk] == [3]
    assert all(torch.equal(snaps[2][0][k], snaps[3][0][k]) for k in snaps[2][0])
    assert not all(torch.equal(snaps[3][0][k], snaps[4][0][k]) for k in snaps[3][0])


def test_corrupt_checkpoints_named_and_refused(tmp_path, det_torch, image_folder):
    data = image_folder(tmp_path / "imgs")
    run = tmp_path / "run"
    pretrain(tiny_cfg(data, max_steps=6, keep_checkpoints=3), run, echo=quiet)
    m = CheckpointManager(run / "checkpoints")
    c2, c4, c6 = m.list()
    c6.write_bytes(c6.read_bytes()[:-1])  # truncated by one byte
    msgs: list[str] = []
    with pytest.warns(ResumeConfigWarning, match="checkpoint-00000006"):
        path, state = m.resolve("auto", warn=msgs.append)
    assert path == c4 and state["step"] == 4 and "checkpoint-00000006.pth" in msgs[0]
    with pytest.raises(CheckpointError, match="checkpoint-00000006.pth"):
        m.resolve(str(c6))
    c4.write_bytes(b"")  # zero-length
    c2.write_text("not a checkpoint at all")  # wrong format
    with pytest.warns(ResumeConfigWarning), pytest.raises(CheckpointError, match="no valid checkpoint.*resume=none"):
        pretrain(tiny_cfg(data), run, echo=quiet)  # never a silent restart from scratch
    safe = tmp_path / "other.pth"
    torch.save({"model": {}}, safe)
    with pytest.raises(CheckpointError, match="other.pth is not an MAE training checkpoint"):
        m.resolve(str(safe))


def test_resume_with_changed_batch_size_warns_and_lists_changes(tmp_path, det_torch, image_folder):
    data = image_folder(tmp_path / "imgs")
    run = tmp_path / "run"
    pretrain(tiny_cfg(data, max_steps=2), run, echo=quiet)
    msgs: list[str] = []
    with pytest.warns(ResumeConfigWarning, match=r"batch_size: 4 -> 2.*effective_batch: 8 -> 4"):
        res = pretrain(tiny_cfg(data, batch_size=2, max_steps=4), run, echo=msgs.append)
    assert res["resumed_from"].name == "checkpoint-00000002.pth" and res["steps"] == 4
    assert any("changed settings" in m for m in msgs)
    with pytest.raises(ValueError, match="another model.*embed_dim: 32 -> 64"):
        pretrain(tiny_cfg(data, model=MAEConfig(**{**TINY, "embed_dim": 64})), run, echo=quiet)


def test_failed_save_does_not_prune(tmp_path, monkeypatch):
    import mvp_tr.mae.checkpoints as ck

    m = CheckpointManager(tmp_path / "c", keep=2)
    state = {"model": {"w": torch.ones(2)}, "optimizer": {}, "scaler": {}, "step": 0, "epoch": 0,
             "samples_in_epoch": 0, "rng": [], "config": {}}
    m.save(state, 1)
    m.save(state, 2)

    def broken(obj, path):
        raise OSError("disk full")

    monkeypatch.setattr(ck, "atomic_save", broken)
    with pytest.raises(OSError, match="disk full"):
        m.save(state, 3)
    assert [p.name for p in m.list()] == ["checkpoint-00000001.pth", "checkpoint-00000002.pth"]
    monkeypatch.undo()
    m.save(state, 3)
    assert [p.name for p in m.list()] == ["checkpoint-00000002.pth", "checkpoint-00000003.pth"]
    with pytest.raises(CheckpointError, match="holds NaN"):
        m.save({**state, "model": {"w": torch.tensor([float("nan")])}}, 4)


def test_skip_fraction_aborts_training_with_summary(tmp_path, image_folder):
    from mvp_tr.mae.data import BadDataError

    data = image_folder(tmp_path / "imgs", n=20)
    for i in range(20):
        (data / f"{i:03d}b.png").write_bytes(b"<html>not an image</html>")  # every other file is bad
    seen = []
    with pytest.raises(BadDataError, match=r"of 100 images were unreadable .*max_skip_fraction=0.1"):
        pretrain(tiny_cfg(data, accum_iter=1, epochs=5, checkpoint_every=100), tmp_path / "run",
                 callbacks=[seen.append], echo=quiet)
    assert len(seen) == 25  # 25 steps x 4 images, then the check fires
