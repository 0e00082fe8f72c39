"""The validation split: fixed variations off the test grid, reachable in the tasks and the protocol;
training refuses frames recorded at any evaluation variation."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

import tasks
from mvp_tr.config import BCConfig, ControllerConfig
from mvp_tr.bc.train import refuse_evaluation_frames, train_bc
from mvp_tr.core import keys
from mvp_tr.core.errors import UserError
from mvp_tr.data import EpisodeDataset, EpisodeWriter
from mvp_tr.testing import FakeReachEnv, fake_expert
from mvp_tr.evaluate import Contender, evaluate_protocol
from mvp_tr.study.contenders import EncoderChoice
from mvp_tr.study.compare import train_contender
from mvp_tr.policy import make_policy


def test_variation_ids_of_both_splits():
    assert keys.num_variations("test") == 16 and keys.num_variations("val") == keys.NUM_VAL_VARIATIONS == 9
    assert [keys.variation_id(k) for k in (0, 15)] == [0, 15]
    assert [keys.variation_id(k, "val") for k in (0, 8)] == [16, 24]
    assert keys.split_of(-1) is None and keys.split_of(7) == ("test", 7) and keys.split_of(24) == ("val", 8)
    for bad in ((16, "test"), (9, "val"), (-1, "val"), (True, "test")):
        with pytest.raises(ValueError, match="out of range"):
            keys.variation_id(*bad)
    with pytest.raises(ValueError, match="split='train' is unknown"):
        keys.num_variations("train")
    with pytest.raises(ValueError, match="neither"):
        keys.split_of(25)


def _object_xy(core) -> np.ndarray:
    """Where the task's object stands (the fridge: its front centre, from the model)."""
    if core.name in ("close_fridge", "close_fridge_wide"):
        return core.model.body_pos[core.model.body("fridge").id][:2].copy()
    body = {"reach_block": "block", "pick_cube": "cube", "push_cube": "cube", "pick_sink": "bottle",
            "allegro_reach": "object", "allegro_flip": "cube",
            "allegro_reach_wide": "object", "allegro_flip_wide": "cube", "allegro_flip_target": "cube"}.get(core.name)
    return core.data.body(body or core.fruit).xpos[:2].copy()


@pytest.mark.parametrize("name", tasks.list_tasks())
def test_val_variations_are_off_the_test_grid_fixed_and_stateless(name):
    core = tasks.make_sim(name, image_size=16, seed=0)
    try:
        test_xy = []
        for k in range(16):
            core.set_variation(k)
            assert core.reset()["variation"] == k
            test_xy.append(_object_xy(core))
        first = {}
        for j in range(9):
            core.set_variation(j, split="val")
            assert core.reset()["variation"] == 16 + j
            centre = core.centre_pose()  # the arm's 7 joints (its gripper open), the hand's 16
            np.testing.assert_allclose(core.joint_state()[:len(centre)], centre, atol=1e-6)  # robot at home
            first[j] = core.data.qpos.copy(), _object_xy(core)
        gap = min(np.linalg.norm(v[1] - t) for v in first.values() for t in test_xy)
        # 1 cm on the arm's 20 cm areas; the hand's patches are 2-4 cm, so there: 40 % of the test grid's spacing
        spacing = min(np.linalg.norm(a - b) for i, a in enumerate(test_xy) for b in test_xy[i + 1:])
        assert gap > min(0.01, 0.4 * spacing), f"a val position is {gap * 100:.1f} cm from a test position"
        assert len({tuple(np.round(v[1], 4)) for v in first.values()}) == 9  # nine distinct positions
        # random resets in between (and, for pick_fruit, a changed success tally) change nothing
        core.set_variation(None)
        for _ in range(3):
            core.reset()
        if hasattr(core, "fruit_successes"):
            core.fruit_successes[:] = np.arange(8)[::-1]
        for j in (8, 0, 4):
            core.set_variation(j, "val")
            core.reset()
            np.testing.assert_array_equal(core.data.qpos, first[j][0])
    finally:
        core.close()


def test_pick_fruit_val_split_neither_reads_nor_counts_the_balance():
    core = tasks.make_sim("pick_fruit", image_size=16, seed=0)
    expert = tasks.expert("pick_fruit")(core)
    try:
        core.set_variation(3, "val")
        core.reset()
        for _ in range(core.max_steps):
            _, _, terminated, _, info = core.step(expert.act())
            if terminated:
                break
        assert info["success"] and core.fruit == "orange"  # FRUITS[3 % 8]
        assert core.fruit_successes.sum() == 0
    finally:
        core.close()


def test_split_api_of_the_adapters():
    env = tasks.make_env("reach_block", image_size=32, seed=0)
    env.set_variation(8, split="val")
    td = env.reset()
    assert td[keys.VARIATION].item() == 24 and env.observation_spec[keys.VARIATION].is_in(td[keys.VARIATION])
    assert env.num_val_variations == 9
    td = env.rollout(3, policy=tasks.expert("reach_block")(env))
    assert (td[keys.VARIATION] == 24).all()
    for bad, split in ((9, "val"), (16, "test")):
        with pytest.raises(ValueError, match=f"{split} variation {bad} is out of range"):
            env.set_variation(bad, split=split)
    with pytest.raises(ValueError, match="split='train' is unknown"):
        env.set_variation(0, split="train")
    env.set_variation(None)
    assert env.reset()[keys.VARIATION].item() == keys.RANDOM_VARIATION
    env.close()
    genv = gymnasium.make("mvp_tr/ReachBlock-v0", image_size=16)
    obs, _ = genv.reset(seed=0, options={"variation": 2, "split": "val"})
    assert obs["variation"].tolist() == [18] and genv.observation_space["variation"].contains(obs["variation"])
    obs, _ = genv.reset(options={"variation": 2})
    assert obs["variation"].tolist() == [2]
    genv.close()


class _RecordingEnv(FakeReachEnv):
    """FakeReachEnv that records every set_variation call."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.calls = []

    def set_variation(self, k, split="test"):
        self.calls.append((k, split))
        super().set_variation(k, split)


class _TestOnlyEnv(FakeReachEnv):
    """A task with fixed test variations but no validation split."""

    num_val_variations = None

    def set_variation(self, k):
        super().set_variation(k)


class _Zero(torch.nn.Module):
    def forward(self, tensordict):
        return tensordict.set("action", torch.zeros(8))


def test_protocol_runs_the_val_split_and_records_it():
    env, zero = _RecordingEnv(max_steps=2), _Zero()
    out = evaluate_protocol(env, {"a": Contender(zero), "b": Contender(zero)}, split="val", progress=False)
    assert [t.variation for t in out["a"]] == list(range(9)) and {t.split for t in out["b"]} == {"val"}
    assert env.calls[:-1] == [(k, "val") for k in range(9) for _ in "ab"] and env.calls[-1] == (None, "test")
    with pytest.raises(ValueError, match=r"variations must be an integer in \[1, 9\] for the val split"):
        evaluate_protocol(env, {"a": Contender(zero)}, split="val", variations=10, progress=False)
    with pytest.raises(TypeError, match="has no validation split"):
        evaluate_protocol(_TestOnlyEnv(), {"a": Contender(zero)}, split="val", progress=False)
    with pytest.raises(ValueError, match="split='train' is unknown"):
        evaluate_protocol(env, {"a": Contender(zero)}, split="train", progress=False)


def _dataset(root, variations):
    """Episodes of the fake reach task, one per entry: None = a random reset, id k = variation id k."""
    env = FakeReachEnv(image_size=8, max_steps=6)
    with EpisodeWriter(root) as w:
        for v in variations:
            env.set_variation(*((None,) if v is None else (v, "test") if v < 16 else (v - 16, "val")))
            w.add(env.rollout(6, fake_expert(env), break_when_any_done=True))
    return EpisodeDataset(root)


def test_training_refuses_frames_recorded_at_an_evaluation_variation(tmp_path):
    clean = _dataset(tmp_path / "clean", [None, None])
    refuse_evaluation_frames(clean.frames(), source="clean")  # random resets only: fine
    leaky = _dataset(tmp_path / "leaky", [None, 3, None, 19])
    frames = leaky.frames()
    n_bad = int((frames[keys.VARIATION] >= 0).sum())
    assert 0 < n_bad < len(frames)
    choice = EncoderChoice(alias="x", name="mae_vit_tiny", weights="random")
    with pytest.raises(UserError, match=rf"dataset {leaky.root} holds {n_bad} of {len(frames)} frames recorded at "
                                        r"evaluation variations \(ids 3, 19;"):
        train_contender(choice, leaky, camera="wrist", controller={}, bc={}, bc_end_to_end={},
                        out_dir=tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    # the trainer itself refuses too, whoever calls it
    frames[keys.feature_key("wrist")] = torch.randn(len(frames), 4)
    with pytest.raises(UserError, match=f"my frames holds {n_bad} of"):
        train_bc(make_policy(ControllerConfig(feature_dim=4)), frames, BCConfig(epochs=1, warmup_epochs=0), progress=False,
                 source="my frames")
