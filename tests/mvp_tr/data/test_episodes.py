"""Episodes on disk: round trip, dedup of next images, rejection, verification, collect."""

from __future__ import annotations

import json
import logging
import os
import pickle

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict

from mvp_tr.core import keys as K
from mvp_tr.data import EpisodeDataset, EpisodeRejected, EpisodeWriter, collect_demos
from mvp_tr.testing import FakeReachEnv, fake_expert

CAMS = ("wrist", "table")


def rollouts(n, **kw):
    env = FakeReachEnv(cameras=kw.pop("cameras", CAMS), image_size=kw.pop("image_size", 8), **kw)
    return [env.rollout(env.max_steps, fake_expert(env), break_when_any_done=True) for _ in range(n)]


def write(root, eps, meta=None):
    with EpisodeWriter(root, meta=meta or {"task": "fake"}) as w:
        return [w.add(e) for e in eps]


def test_round_trip_equal_tensors_including_next_images(tmp_path):
    eps = rollouts(3)
    assert write(tmp_path, eps) == [0, 1, 2]
    ds = EpisodeDataset(tmp_path)
    assert len(ds) == 3 and ds.num_frames == sum(e.batch_size[0] for e in eps)
    assert ds.meta["num_episodes"] == 3 and ds.meta["num_frames"] == ds.num_frames
    assert ds.meta["cameras"] == ["table", "wrist"] and ds.meta["image_size"] == 8 and ds.meta["fps"] == 5
    for i, ref in enumerate(eps):
        ep = ds.episode(i)
        assert set(ep.keys(True, True)) == set(ref.keys(True, True))
        for k, v in ref.items(True, True):
            assert torch.equal(ep[k], v), k
        nxt = ep["next", "observation", "image", "wrist"]
        assert isinstance(nxt, MemoryMappedTensor)
        # root and next images are two views of one stored [T+1] memmap
        assert nxt.untyped_storage().data_ptr() == ep["observation", "image", "wrist"].untyped_storage().data_ptr()
        assert ds.images(i, "table").shape == (ref.batch_size[0] + 1, 3, 8, 8)


def test_next_images_are_not_stored_twice(tmp_path):
    eps = rollouts(2)
    write(tmp_path, eps)
    ep_dir = tmp_path / "episode_000000"
    assert not list(ep_dir.rglob("next/observation/image/*.memmap"))
    T = eps[0].batch_size[0]
    stored = sum(p.stat().st_size for p in ep_dir.rglob("*/image/*.memmap"))
    assert stored == len(CAMS) * (T + 1) * 3 * 8 * 8


def test_reading_never_changes_the_files(tmp_path):
    write(tmp_path, rollouts(1))
    ds = EpisodeDataset(tmp_path)
    before = ds.episode(0)["action"].clone()
    ds.episode(0)["action"].fill_(7.0)                          # copy-on-write: this process only
    assert (ds.episode(0)["action"] == 7).all()
    assert torch.equal(EpisodeDataset(tmp_path).episode(0)["action"], before)
    assert len(EpisodeDataset(tmp_path, verify=True)) == 1      # still matches its sha256


def test_frames_gather_and_fingerprint(tmp_path):
    eps = rollouts(3)
    write(tmp_path, eps[:2])
    ds = EpisodeDataset(tmp_path)
    f = ds.frames()
    lengths = [e.batch_size[0] for e in eps[:2]]
    assert f.batch_size[0] == sum(lengths)
    assert K.image_key("wrist") not in f.keys(True, True)       # pixels only when asked
    assert f[K.EPISODE].tolist() == [0] * lengths[0] + [1] * lengths[1]
    assert f[K.STEP].tolist() == list(range(lengths[0])) + list(range(lengths[1]))
    assert torch.equal(f[K.ACTION], torch.cat([e[K.ACTION] for e in eps[:2]]))
    idx = torch.tensor([sum(lengths) - 1, 0, lengths[0] - 1, lengths[0]])  # any order, across episodes
    g = ds.gather(idx, keys=[K.image_key("wrist"), K.ACTION])
    assert torch.equal(g[K.ACTION], f[K.ACTION][idx]) and torch.equal(g[K.EPISODE], f[K.EPISODE][idx])
    assert torch.equal(g[K.image_key("wrist")], ds.frames(keys=[K.image_key("wrist")])[K.image_key("wrist")][idx])
    fp = ds.fingerprint
    assert EpisodeDataset(tmp_path).fingerprint == fp
    with EpisodeWriter(tmp_path) as w:
        w.add(eps[2])
    assert EpisodeDataset(tmp_path).fingerprint != fp
    assert EpisodeDataset(tmp_path, num_episodes=2).fingerprint == fp
    with pytest.raises(ValueError, match="holds 3 episodes, 5 asked"):
        EpisodeDataset(tmp_path, num_episodes=5)


def test_nan_episode_rejected_and_nothing_written(tmp_path):
    (bad,) = rollouts(1, nan_at=(1, 2))
    with EpisodeWriter(tmp_path) as w:
        with pytest.raises(EpisodeRejected, match=r"NaN/inf in '(next/)?observation/state' at step [12]"):
            w.add(bad)
        assert len(w) == 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(("episode_", ".partial-"))]
    assert json.loads((tmp_path / "meta.json").read_text())["num_episodes"] == 0


def test_length_shape_and_camera_mismatches_rejected(tmp_path):
    good = rollouts(1)[0]
    loose = TensorDict({"action": torch.zeros(5, 8), "observation": {"state": torch.zeros(6, 8)}}, [])
    with EpisodeWriter(tmp_path) as w:
        with pytest.raises(EpisodeRejected, match=r"length mismatch .*action: 5.*observation/state: 6"):
            w.add(loose)
        w.add(good)
        other = good.clone()
        other.set(K.STATE, torch.zeros(good.batch_size[0], 7))
        with pytest.raises(EpisodeRejected, match=r"observation/state: dataset .*\[8\].* vs episode .*\[7\]"):
            w.add(other)
        with pytest.raises(EpisodeRejected, match="cameras"):
            w.add(rollouts(1, cameras=("wrist",))[0])
        crossed = torch.cat([good, good])                       # two trajectories in one TD
        with pytest.raises(EpisodeRejected, match="crosses a reset"):
            w.add(crossed)
        chw = good.clone()                                      # the image key's layout before torchrl's
        for key in (K.image_key(c) for c in CAMS):
            for k in (key, K.next_key(key)):
                chw.set(k, chw.get(k).permute(0, 3, 1, 2).contiguous())
        with pytest.raises(EpisodeRejected, match=r"must be uint8 \[T,H,W,3\].*channels first"):
            w.add(chw)
        assert len(w) == 1


def test_frames_stored_channels_first_and_read_back_in_the_key_layout(tmp_path):
    """The key is [T,H,W,3]; the memmap on disk is [T+1,3,H,W], as datasets written before hold them."""
    (ep,) = rollouts(1)
    write(tmp_path, [ep])
    ds = EpisodeDataset(tmp_path)
    img = ep[K.image_key("wrist")]
    want = torch.cat([img, ep[K.next_key(K.image_key("wrist"))][-1:]]).permute(0, 3, 1, 2).contiguous()
    raw = (tmp_path / "episode_000000" / "frames" / "observation" / "image" / "wrist.memmap").read_bytes()
    assert raw == want.numpy().tobytes()
    manifest = json.loads((tmp_path / "episode_000000" / "manifest.json").read_text())
    assert manifest["files"]["frames/observation/image/wrist.memmap"]["shape"] == [img.shape[0] + 1, 3, 8, 8]
    assert ds.meta["schema"]["next/observation/image/wrist"]["shape"] == [3, 8, 8]
    assert torch.equal(ds.images(0, "wrist"), want)
    assert ds.episode(0)[K.image_key("wrist")].shape == img.shape and torch.equal(ds.episode(0)[K.image_key("wrist")], img)
    g = ds.gather(torch.tensor([2, 0]), keys=[K.image_key("wrist")])[K.image_key("wrist")]
    assert g.shape == (2, 8, 8, 3) and torch.equal(g, img[[2, 0]])


def test_bit_flip_quarantines_that_episode_only(tmp_path, caplog):
    eps = rollouts(3)
    write(tmp_path, eps)
    target = tmp_path / "episode_000001" / "frames" / "observation" / "image" / "wrist.memmap"
    raw = bytearray(target.read_bytes())
    raw[10] ^= 0x01
    target.write_bytes(bytes(raw))
    with caplog.at_level(logging.WARNING, logger="mvp_tr.data.episodes"):
        ds = EpisodeDataset(tmp_path)
    assert len(ds) == 2 and ds.episode_ids == [0, 2]
    assert any("episode_000001" in r.message and "sha256" in r.message for r in caplog.records)
    assert torch.equal(ds.episode(1)[K.ACTION], eps[2][K.ACTION])
    (q,) = (tmp_path / "quarantine").iterdir()
    assert q.name.startswith("episode_000001") and "sha256" in (q / "REASON.txt").read_text()
    assert json.loads((tmp_path / "meta.json").read_text())["num_episodes"] == 2
    with EpisodeWriter(tmp_path) as w:                          # the free index is reused: 0..2 again
        assert w.add(eps[1]) == 1
    assert EpisodeDataset(tmp_path).episode_ids == [0, 1, 2]


def test_pickle_or_unknown_files_are_refused(tmp_path, caplog, malicious):
    write(tmp_path, rollouts(2))
    (tmp_path / "episode_000000" / "data" / "evil.pkl").write_bytes(pickle.dumps(malicious.payload))
    with caplog.at_level(logging.WARNING, logger="mvp_tr.data.episodes"):
        ds = EpisodeDataset(tmp_path, verify=False)
    assert len(ds) == 1 and not malicious.fired
    assert any("evil.pkl" in r.message and "no pickle" in r.message for r in caplog.records)


def test_empty_or_wrong_folder_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="holds no episode dataset"):
        EpisodeDataset(tmp_path)
    (tmp_path / "meta.json").write_text('{"format": "something/else"}')
    with pytest.raises(ValueError, match="not an mvp_tr episode dataset"):
        EpisodeWriter(tmp_path)


def test_one_writer_per_folder_and_meta_must_match(tmp_path):
    with EpisodeWriter(tmp_path, meta={"task": "a"}):
        with pytest.raises(RuntimeError, match="another process is writing"):
            EpisodeWriter(tmp_path)
    with pytest.raises(ValueError, match="task='a', not 'b'"):
        EpisodeWriter(tmp_path, meta={"task": "b"})


def test_collect_demos_reuses_extends_and_skips_failures(tmp_path):
    env = FakeReachEnv(image_size=8, fail_episodes={2})
    ds = collect_demos(env, fake_expert(env), tmp_path, 3, progress=False, seed=5)
    assert len(ds) == 3 and env.resets == 4                     # attempt 2 failed and was dropped
    assert all(ds.episode(i)[K.NEXT_SUCCESS].any() for i in range(3))
    assert ds.meta["attempts"] == 4 and ds.meta["num_episodes"] == 3
    again = collect_demos(env, fake_expert(env), tmp_path, 3, progress=False, seed=5)
    assert env.resets == 4 and again.fingerprint == ds.fingerprint
    assert len(collect_demos(env, fake_expert(env), tmp_path, 2, progress=False, seed=5)) == 2
    five = collect_demos(env, fake_expert(env), tmp_path, 5, progress=False, seed=5)
    assert len(five) == 5 and env.resets == 6


def test_collect_is_the_same_in_one_go_or_resumed(tmp_path):
    env = FakeReachEnv(image_size=8)
    one = collect_demos(env, fake_expert(env), tmp_path / "a", 3, progress=False, seed=1)
    env = FakeReachEnv(image_size=8)
    collect_demos(env, fake_expert(env), tmp_path / "b", 1, progress=False, seed=1)
    env = FakeReachEnv(image_size=8, seed=99)                   # a fresh process, another env RNG
    resumed = collect_demos(env, fake_expert(env), tmp_path / "b", 3, progress=False, seed=1)
    assert resumed.fingerprint == one.fingerprint


@pytest.mark.parametrize("bad", [0, -3, 2.5, "20", True])
def test_demos_must_be_positive(tmp_path, bad):
    env = FakeReachEnv(image_size=8)
    with pytest.raises(ValueError, match="demos must be a positive number of episodes"):
        collect_demos(env, fake_expert(env), tmp_path, bad, progress=False)
    assert env.resets == 0


def test_expert_that_always_fails_stops_with_a_clear_error(tmp_path):
    env = FakeReachEnv(image_size=8, fail_episodes=set(range(1, 100)))
    with pytest.raises(RuntimeError, match=r"only 0 of 2 demos .* after 4 rollouts"):
        collect_demos(env, fake_expert(env), tmp_path, 2, progress=False, max_attempts=4)


def test_exception_mid_recording_leaves_a_loadable_dataset(tmp_path):
    env = FakeReachEnv(image_size=8)
    expert = fake_expert(env)

    def flaky(td):
        if env.resets == 3:
            raise ConnectionError("camera unplugged")
        return expert(td)

    with pytest.raises(ConnectionError):
        collect_demos(env, flaky, tmp_path, 5, progress=False)
    ds = EpisodeDataset(tmp_path)
    assert len(ds) == 2 and ds.meta["num_episodes"] == 2
    assert not list(tmp_path.glob(".partial-*"))


def test_tampered_manifest_is_quarantined(tmp_path):
    write(tmp_path, rollouts(2))
    path = tmp_path / "episode_000001" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["files"]["data/action.memmap"]["dtype"] = "load"          # not a dtype: never getattr-called
    path.write_text(json.dumps(manifest))
    ds = EpisodeDataset(tmp_path, verify=False)
    assert len(ds) == 1 and ds.episode_ids == [0]
    reason = next((tmp_path / "quarantine").iterdir()) / "REASON.txt"
    assert "bad dtype/shape 'load'" in reason.read_text()


def test_seeds_share_no_episode_and_old_overlapping_folders_are_refused(tmp_path):
    """attempt a of seed s runs from seed s * 10**6 + a: seed 1's demos are not seed 0's shifted by one."""
    import json

    from mvp_tr.data.episodes import attempt_seed

    firsts = {}
    for s in (0, 1):
        env = FakeReachEnv(image_size=8)
        ds = collect_demos(env, fake_expert(env), tmp_path / f"s{s}", 4, seed=s, progress=False)
        assert ds.meta["attempt_seeds"] == "seed*1000000+attempt"
        firsts[s] = [tuple(ds.episode(i)[K.STATE][0].tolist()) for i in range(4)]
    assert not set(firsts[0]) & set(firsts[1])
    assert attempt_seed(0, 5) == 5 and attempt_seed(2, 5) == 2_000_005
    old = tmp_path / "s1"  # what a seed-1 folder of the old scheme looks like
    meta = json.loads((old / "meta.json").read_text())
    del meta["attempt_seeds"]
    (old / "meta.json").write_text(json.dumps(meta))
    env = FakeReachEnv(image_size=8)
    with pytest.raises(ValueError, match="shares its episodes with the neighbouring seeds: delete the folder"):
        collect_demos(env, fake_expert(env), old, 6, seed=1, progress=False)
