"""Offline comparison on a recorded dataset (mvp_tr.study.offline): the split, the subset view, the action
errors and their intervals, run_offline end to end, and one clear error per bad input before any work."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from mvp_tr.config import BCConfig, ControllerConfig
from mvp_tr.bc.train import train_bc
from mvp_tr.bc.saved import load_policy
from mvp_tr.core import keys
from mvp_tr.core.errors import UserError
from mvp_tr.data import EpisodeDataset, EpisodeWriter, cached_features
from mvp_tr.evaluate import Contender
from mvp_tr.study.offline import EpisodeSubset, episode_errors, paired_differences, predict_actions, run_offline, split_episodes, summarise
from mvp_tr.policy import controller_of, make_policy
from mvp_tr.testing import FakeEncoder, FakeReachEnv

SIZE = 16


def write_dataset(root, episodes: int = 30, *, image_size: int = SIZE, seed: int = 0, meta=None,
                  variation=None) -> Path:
    """FakeReachEnv rollouts of a slow expert (steps of at most 0.1, so 4-9 steps) into ``root`` with
    EpisodeWriter; the last action dimension is a binary gripper command: 1 where the target lies at x > 0."""
    env = FakeReachEnv(image_size=image_size, max_steps=12, seed=seed)
    env.set_variation(variation)

    def expert(td):
        return td.set("action", (env.target - td["observation", "state"]).clamp(-0.1, 0.1))

    with EpisodeWriter(root, meta={"task": "fake_reach", "source": "FakeReachEnv", **(meta or {})}) as w:
        for _ in range(episodes):
            td = env.rollout(12, expert, break_when_any_done=True)
            td["action"][:, -1] = float(env.target[0] > 0)
            w.add(td)
    return Path(root)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """60 episodes (~330 steps): enough for a policy to generalise to the 12 held out."""
    return write_dataset(tmp_path_factory.mktemp("offline") / "episodes", 60)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """8 episodes, for run_offline with real encoders (a ViT on every frame)."""
    return write_dataset(tmp_path_factory.mktemp("offline_small") / "episodes", 8)


def test_the_split_is_fixed_disjoint_and_holds_out_at_least_one():
    train, held = split_episodes(10, 0.2, seed=0)
    assert (train, held) == split_episodes(10, 0.2, seed=0) and sorted(train + held) == list(range(10))
    assert len(held) == 2 and train == sorted(train) and held == sorted(held)
    assert len({tuple(split_episodes(10, 0.2, seed=s)[1]) for s in range(6)}) > 1  # the seed draws the split
    assert len(split_episodes(10, 0.01)[1]) == 1 and split_episodes(2, 0.2)[1] in ([0], [1])
    assert len(split_episodes(3, 0.99)[0]) == 1  # never every episode held out
    for n, heldout, match in [(1, 0.2, "holds 1 episode"), (0, 0.2, "at least 2"), (10, 0.0, "fraction in"),
                              (10, 1.0, "fraction in"), (10, True, "fraction in")]:
        with pytest.raises(UserError, match=match):
            split_episodes(n, heldout)


def test_a_subset_reads_its_parents_episodes_and_shares_their_cached_features(dataset, tmp_path):
    ds = EpisodeDataset(dataset)
    sub = EpisodeSubset(ds, [3, 1])
    assert len(sub) == 2 and sub.episode_ids == [3, 1] and sub.lengths == [ds.lengths[3], ds.lengths[1]]
    assert torch.equal(sub.episode(0)["action"], ds.episode(3)["action"])
    assert torch.equal(sub.images(1, "wrist"), ds.images(1, "wrist"))
    assert sub.frames()["action"].shape[0] == sub.num_frames == ds.lengths[3] + ds.lengths[1]
    with pytest.raises(IndexError):
        sub.episode(2)
    enc = FakeEncoder(embed_dim=4)
    part = cached_features(sub, enc, cache_root=tmp_path, progress=False)
    encoded = enc.frames
    assert encoded == sub.num_frames + len(sub)  # every frame and each episode's final one
    full = cached_features(ds, enc, cache_root=tmp_path, progress=False)
    assert enc.frames - encoded == ds.num_frames + len(ds) - encoded  # the subset's episodes were not encoded again
    starts = np.cumsum([0, *ds.lengths])
    fk = keys.feature_key("wrist")
    assert torch.equal(part[fk][:ds.lengths[3]], full[fk][starts[3]:starts[4]])


def test_a_trained_policy_errs_less_than_an_untrained_one_and_than_zeros(dataset):
    ds = EpisodeDataset(dataset)
    train_pos, held_pos = split_episodes(len(ds), 0.2, seed=0)
    train, held = EpisodeSubset(ds, train_pos), EpisodeSubset(ds, held_pos)
    enc = FakeEncoder(embed_dim=2 * SIZE, spatial=True)  # sees the target, which the actions head for
    frames = cached_features(train, enc, cache_root=dataset.parent / "cache", progress=False)
    std = frames["action"].double().std(0, unbiased=False).clamp_min(1e-3)
    recorded = [held.episode(i)["action"] for i in range(len(held))]

    def errors(policy):
        contender = Contender(policy, SimpleNamespace(encoder=enc))
        predicted = predict_actions(contender, held, camera="wrist", cache_root=dataset.parent / "cache")
        return summarise(episode_errors(predicted, recorded, std, (0.0, 1.0)), draws=500)

    torch.manual_seed(0)
    untrained = make_policy(ControllerConfig(feature_dim=2 * SIZE))
    controller_of(untrained).set_statistics(frames[keys.STATE], frames["action"], feature=frames[keys.feature_key("wrist")])
    torch.manual_seed(0)
    policy = make_policy(ControllerConfig(feature_dim=2 * SIZE))
    train_bc(policy, frames, BCConfig(epochs=50, batch_size=32, warmup_epochs=5), progress=False)
    trained, before = errors(policy), errors(untrained)
    zeros = summarise(episode_errors([torch.zeros_like(r) for r in recorded], recorded, std, (0.0, 1.0)), draws=500)
    assert trained["action_nmse"] < 0.3 * min(before["action_nmse"], zeros["action_nmse"]), (trained, before, zeros)
    assert trained["gripper_accuracy"] >= 0.9 > before["gripper_accuracy"] - 0.5
    lo, hi = trained["action_nmse_ci95"]
    assert lo <= trained["action_nmse"] <= hi
    diff = paired_differences({"trained": trained["per_episode_nmse"], "zeros": zeros["per_episode_nmse"]}, draws=500)[0]
    assert diff["difference"] < 0 and diff["distinguishable"]


def test_errors_intervals_and_paired_differences_by_hand():
    e = episode_errors([torch.tensor([[1.0, 0.0], [3.0, 1.0]])], [torch.zeros(2, 2)], torch.tensor([1.0, 2.0]),
                       (0.0, 1.0))
    assert e["mse"].tolist() == [[5.0, 0.5]] and e["nmse"].tolist() == [[5.0, 0.125]]
    assert e["gripper"].tolist() == [0.5]  # 0.0 vs 0 right, 1.0 (> 0.5) vs 0 wrong
    s = summarise(e, draws=200)
    assert s["action_mse"] == 2.75 and s["action_nmse_ci95"] is None  # one episode: no interval
    same = paired_differences({"a": [0.1, 0.2, 0.3], "b": [0.1, 0.2, 0.3]}, draws=200)[0]
    assert same["difference"] == 0 and same["ci95"] == [0.0, 0.0] and not same["distinguishable"]
    noisy = paired_differences({"a": [0.1, 0.5, 0.2, 0.6], "b": [0.5, 0.1, 0.6, 0.2]}, draws=2000)[0]
    assert noisy["ci95"][0] < 0 < noisy["ci95"][1] and not noisy["distinguishable"]
    assert len(paired_differences({"a": [1.0], "b": [2.0], "c": [3.0]})) == 3
    assert not paired_differences({"a": [1.0], "b": [2.0]})[0]["distinguishable"]  # one episode tells nothing
    with pytest.raises(ValueError, match="same episodes"):
        episode_errors([torch.zeros(2, 2)], [torch.zeros(3, 2)], torch.ones(2))


TINY = dict(encoders=["mae_vit_tiny_112:random", "scratch_convnet"], seed=0, progress=False, device="cpu", draws=1000,
            bc={"epochs": 100, "batch_size": 64, "warmup_epochs": 5},
            bc_end_to_end={"epochs": 1, "batch_size": 64, "warmup_epochs": 0})


@pytest.fixture(scope="module")
def offline_run(small):
    run_dir, lines = small.parent / "run", []
    results = run_offline(data=small, run_dir=run_dir, data_root=str(small.parent / "data"), echo=lines.append,
                          resume=True, **TINY)
    return run_dir, results, lines


def test_run_offline_trains_every_encoder_and_reports_action_errors(offline_run, small):
    run_dir, res, lines = offline_run
    ds = EpisodeDataset(small)
    train, held = split_episodes(len(ds))
    assert res["split"]["train_episodes"] == train and res["split"]["heldout_episodes"] == held
    assert res["task"] == "fake_reach" and res["demos"] == len(train) and res["image_size"] == SIZE
    assert res["camera"] == "wrist" and res["state_dim"] == res["action_dim"] == 8 and res["gripper_levels"] == [0, 1]
    assert "offline" in res["evaluation"] and "success_rate" not in json.dumps(res)
    for alias in TINY["encoders"]:
        e = res["encoders"][alias]
        assert len(e["per_episode_nmse"]) == len(held) and len(e["mse_per_dim"]) == 8
        assert e["action_nmse_ci95"][0] <= e["action_nmse"] <= e["action_nmse_ci95"][1]
        assert 0 <= e["gripper_accuracy"] <= 1 and (run_dir / "policies" / alias / "model.safetensors").exists()
    zeros = res["baselines"]["zeros"]
    assert zeros["action_mse"] == pytest.approx(np.mean([(ds.episode(i)["action"].double() ** 2).mean().item()
                                                         for i in held]))
    assert [(p["a"], p["b"]) for p in res["paired"]] == [tuple(TINY["encoders"])]
    report = (run_dir / "report.md").read_text()
    assert "**OFFLINE EVALUATION**" in report and "not task success" in report
    assert "| mae_vit_tiny_112:random |" in report and "predict zeros (baseline)" in report
    assert ("cannot be told apart" in report) != res["paired"][0]["distinguishable"]
    assert (run_dir / "offline.png").read_bytes()[:4] == b"\x89PNG"
    assert any(line.startswith("[preflight]") for line in lines)


def test_the_reported_errors_are_the_saved_policys_on_the_held_out_episodes(offline_run, small):
    """Recomputed from policies/<alias>/, the encoder and the held-out episodes alone."""
    from encoders import create_encoder

    run_dir, res, _ = offline_run
    ds = EpisodeDataset(small)
    held = EpisodeSubset(ds, res["split"]["heldout_episodes"])
    enc = create_encoder("mae_vit_tiny_112", weights="random")
    policy = load_policy(run_dir / "policies" / "mae_vit_tiny_112:random")
    predicted = predict_actions(Contender(policy, SimpleNamespace(encoder=enc)), held, camera="wrist",
                                cache_root=small.parent / "data" / "features")
    errors = episode_errors(predicted, [held.episode(i)["action"] for i in range(len(held))],
                            torch.tensor(res["train_action_std"]))
    assert errors["nmse"].mean(1).tolist() == pytest.approx(res["encoders"]["mae_vit_tiny_112:random"]["per_episode_nmse"])
    assert torch.allclose(torch.tensor(res["trace"]["predicted"]["mae_vit_tiny_112:random"]), predicted[0], atol=1e-6)


def test_a_rerun_of_the_same_config_is_not_recomputed(offline_run, small):
    run_dir, res, _ = offline_run
    policy = run_dir / "policies" / "scratch_convnet"
    mtime, lines = policy.stat().st_mtime_ns, []
    again = run_offline(data=small, run_dir=run_dir, data_root=str(small.parent / "data"), echo=lines.append,
                        resume=True, **TINY)
    assert again["config_hash"] == res["config_hash"] and policy.stat().st_mtime_ns == mtime
    assert any("not recomputed" in line for line in lines)


def test_a_run_dir_of_another_config_is_refused_then_replaced_whole(offline_run, small, tmp_path):
    import shutil

    from mvp_tr.results.document import read_results

    src, res, _ = offline_run
    run_dir = tmp_path / "run"
    shutil.copytree(src, run_dir)
    assert read_results(run_dir / "results.json") == res  # the offline kind passes the check it is read with
    kw = {**TINY, "encoders": ["scratch_convnet"], "data": small, "run_dir": run_dir,
          "data_root": str(small.parent / "data"), "echo": lambda _: None}
    with pytest.raises(UserError, match=rf"^{run_dir} holds the outputs of another config \(.*config_hash "
                                        rf"{res['config_hash']}; .*pass overwrite=true"):
        run_offline(**kw)
    assert json.loads((run_dir / "results.json").read_text()) == res
    again = run_offline(**kw, overwrite=True)
    assert list(again["encoders"]) == ["scratch_convnet"] and read_results(run_dir / "results.json") == again
    assert sorted(p.name for p in (run_dir / "policies").iterdir()) == ["scratch_convnet"]
    assert not (run_dir / ".overwrite").exists() and not (run_dir / ".replaced").exists()


def _empty(root):
    EpisodeWriter(root).close()
    return root


def _other_format(root):
    root.mkdir()
    (root / "meta.json").write_text(json.dumps({"format": "lerobot/v3"}))
    return root


@pytest.mark.parametrize("make, change, message", [
    (lambda d, t: t / "nowhere", {}, "does not exist"),
    (lambda d, t: t, {}, "not an mvp_tr episode dataset"),                      # a folder without meta.json
    (lambda d, t: _other_format(t / "other"), {}, "not an mvp_tr episode dataset"),
    (lambda d, t: _empty(t / "empty"), {}, "no complete episode"),
    (lambda d, t: write_dataset(t / "one", 1), {}, "holds 1 episode"),
    (lambda d, t: write_dataset(t / "at_test_variation", 3, variation=5), {}, "recorded at evaluation variations"),
    (lambda d, t: d, {"camera": "table"}, "camera=table is not in"),
    (lambda d, t: d, {"image_size": 224}, "image_size=224 but"),
    (lambda d, t: d, {"demos": 7}, r"demos must be an integer in \[1, 6\]"),
    (lambda d, t: d, {"controller": {"state_dim": 7}}, "controller.state_dim=7 but"),
    (lambda d, t: d, {"heldout": 1.5}, "offline.heldout must be a fraction"),
    (lambda d, t: d, {"bc": {"epoch": 3}}, "bc has unknown option"),
    (lambda d, t: d, {"encoders": ["mae_vit_tiny_112:/no/such/file.pth"]}, "no/such/file.pth"),
    (lambda d, t: d, {"encoders": ["oracle_state"]}, "oracle_state needs the privileged state"),
])
def test_bad_input_is_one_clear_error_before_any_work(small, tmp_path, make, change, message):
    run_dir = tmp_path / "run"
    with pytest.raises(UserError, match=message):
        run_offline(**{**TINY, "data": make(small, tmp_path), "run_dir": run_dir, "echo": lambda _: None, **change})
    assert not run_dir.exists()
