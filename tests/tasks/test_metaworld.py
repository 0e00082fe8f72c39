"""task=metaworld/<name>: MetaWorld v3 through the pipeline's keys, experts, protocol and compare.

Needs the [metaworld] extra, in its own venv (it pins mujoco==3.3.0; docs/external.md):
``pip install -e '.[dev,metaworld]' -c constraints-metaworld.txt``. In the main venv only the
missing-extra error runs; the rest is skipped.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import tasks
from mvp_tr.core.errors import UserError
from tasks.envs.metaworld import EVALUATION_SEED  # the module imports without the extra (metaworld is lazy)
from tests import ROOT

R3M_TASKS = ("assembly", "bin-picking", "button-press-topdown", "drawer-open", "hammer")


@pytest.fixture
def mw():
    return pytest.importorskip("metaworld", reason="MetaWorld is the [metaworld] extra, in its own venv (docs/external.md)")


def test_missing_extra_is_one_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "metaworld", None)  # as if not installed (import raises ImportError)
    with pytest.raises(UserError, match=r"MetaWorld tasks need the \[metaworld\] extra.*pip install -e '\.\[metaworld\]' "
                                        r"-c constraints-metaworld\.txt"):
        tasks.task_class("metaworld/drawer-open")
    from mvp_tr.study.inputs import check_env_inputs

    with pytest.raises(UserError, match=r"\[metaworld\] extra"):
        check_env_inputs("metaworld/drawer-open", cameras=["wrist"], image_size=64, seed=0)


def test_unknown_task_lists_the_available_ones(mw):
    with pytest.raises(UserError, match=r"unknown MetaWorld task 'metaworld/drawer-opn'; available: .*'metaworld/drawer-open'"):
        tasks.task_class("metaworld/drawer-opn")
    from tasks.envs.metaworld import list_metaworld_tasks

    assert {f"metaworld/{n}" for n in R3M_TASKS} <= set(list_metaworld_tasks())
    assert not any(n.startswith("metaworld/") for n in tasks.list_tasks())  # the project's own list is unchanged
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['robot'\]"):
        tasks.make_sim("metaworld/hammer", robot="menagerie")
    with pytest.raises(ValueError, match="over MetaWorld's limit of 500"):
        tasks.make_sim("metaworld/hammer", max_steps=600)


def test_specs_keys_and_both_cameras(mw):
    from torchrl.envs.utils import check_env_specs

    env = tasks.make_env("metaworld/drawer-open", cameras=("wrist", "table"), image_size=48, seed=0)
    check_env_specs(env, seed=0)
    td = env.reset()
    for cam in ("wrist", "table"):
        img = td["observation", "image", cam]
        assert img.shape == (48, 48, 3) and img.dtype == torch.uint8 and img.float().std() > 10
    assert not torch.equal(td["observation", "image", "wrist"], td["observation", "image", "table"])
    core = env.core
    np.testing.assert_allclose(td["observation", "state"].numpy(), core.env_obs[:4].astype(np.float32))  # hand xyz + gripper
    assert env.action_spec.space.low.tolist() == [-1.0] * 4 and env.action_spec.space.high.tolist() == [1.0] * 4
    # the privileged state (oracle_state's input): MetaWorld's current frame and goal, not the previous frame
    obs = core.env_obs.astype(np.float32)
    np.testing.assert_array_equal(td["observation", "privileged"].numpy(), np.concatenate([obs[:18], obs[36:39]]))
    assert len(core.privileged_names) == 21 == env.observation_spec["observation", "privileged"].shape[0]
    env.close()


def test_table_camera_is_metaworlds_corner_turned_upright(mw):
    from tasks.sim.render import CameraRenderer

    core = tasks.make_sim("metaworld/hammer", cameras=("table",), image_size=32)
    frame = core.reset()["image"]["table"]
    raw = CameraRenderer(core.env.model, ("corner",), 32).render(core.env.data)["corner"]
    np.testing.assert_array_equal(frame, raw[::-1, ::-1])  # [H, W, 3]: rows and columns reversed
    core.close()


def test_gymnasium_check_env_on_the_registered_id(mw):
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    from tasks.envs.metaworld import register_gym_ids

    assert "mvp_tr/MetaWorldDrawerOpen-v0" in register_gym_ids()
    assert tasks.gym_id("metaworld/drawer-open") == "mvp_tr/MetaWorldDrawerOpen-v0"
    env = gymnasium.make("mvp_tr/MetaWorldDrawerOpen-v0", image_size=32)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0, options={"variation": 4})
    assert obs["image"]["wrist"].shape == (32, 32, 3) and obs["variation"].tolist() == [4]
    env.close()


@pytest.mark.parametrize("task", R3M_TASKS)
def test_expert_succeeds_on_fixed_variations(mw, task):
    name = f"metaworld/{task}"
    core = tasks.make_sim(name, image_size=16)
    expert = tasks.expert(name)(core)
    for k, split in ((0, "test"), (7, "test"), (3, "val")):
        core.set_variation(k, split)
        core.reset()
        while True:
            _, _, terminated, truncated, info = core.step(expert.act())
            if terminated or truncated:
                break
        assert info["success"] and core.steps < core.max_steps, (task, split, k, core.steps)
    core.close()


def test_variations_are_reproducible_and_apart_from_training_resets(mw):
    a, b = tasks.make_sim("metaworld/assembly", image_size=16), tasks.make_sim("metaworld/assembly", image_size=16)
    starts = []
    for split, n in (("test", 16), ("val", 9)):
        for k in range(n):
            a.set_variation(k, split)
            b.set_variation(k, split)
            oa = a.reset()
            b.reset()
            a.reset()  # the same k again: stateless
            np.testing.assert_array_equal(a.start_vector, b.start_vector)
            np.testing.assert_array_equal(oa["image"]["wrist"], a.render()["wrist"])
            starts.append(a.start_vector)
    starts = np.stack(starts)  # [25, d]
    assert len(np.unique(starts.round(6), axis=0)) == 25
    a.set_variation(None)
    a.seed(0)
    training, batches = [], set()
    for _ in range(120):  # more than one batch of MetaWorld's 50 starts
        a.reset()
        training.append(a.start_vector)
        batches.add(a.start[0])
    assert len(batches) == 3 and EVALUATION_SEED not in batches
    assert len(np.unique(np.stack(training).round(6), axis=0)) == 120
    gap = np.abs(np.stack(training)[:, None] - starts[None]).max(-1).min()  # nearest eval start, max-abs (m)
    assert gap > 1e-4 and a.reset()["variation"] == -1
    a.seed(0)
    a.reset()
    np.testing.assert_array_equal(a.start_vector, training[0])  # seeded training resets reproduce
    a.close(), b.close()


def test_variations_are_metaworlds_own_mt1_start_states(mw):
    """Test k / val k are MetaWorld's public MT1(name, seed=EVALUATION_SEED).train_tasks[k] / [16 + k]."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    assert EVALUATION_SEED == 1_000_000_000  # documented in docs/external.md: changing it changes every variation
    core = tasks.make_sim("metaworld/hammer", image_size=16)
    env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE["hammer-v3-goal-observable"](seed=0)
    starts = mw.MT1("hammer-v3", seed=EVALUATION_SEED).train_tasks
    for k, split, index in ((0, "test", 0), (15, "test", 15), (0, "val", 16), (8, "val", 24)):
        core.set_variation(k, split)
        core.reset()
        env.set_task(starts[index])
        obs, _ = env.reset()
        assert core.start == (EVALUATION_SEED, index)
        np.testing.assert_array_equal(core.start_observation, obs)
    env.close(), core.close()


def test_hand_start_widens_the_start_keeping_metaworlds_objects_and_fixed_variations(mw):
    """hand_start=h: the hand starts anywhere in MetaWorld's start +- h (x, y), +- h/2 (z), one start per
    fixed variation; the objects and goal are MetaWorld's; the expert still solves it."""
    plain = tasks.make_sim("metaworld/drawer-open", image_size=16)
    wide, again = (tasks.make_sim("metaworld/drawer-open", image_size=16, hand_start=0.1) for _ in range(2))
    home = np.array(plain.env.unwrapped.hand_init_pos)
    hands = []
    for k in range(16):
        for c in (plain, wide, again):
            c.set_variation(k)
            c.reset()
        np.testing.assert_array_equal(wide.start_vector, plain.start_vector)  # the same drawer and goal
        np.testing.assert_array_equal(wide.start_observation, again.start_observation)  # fixed: a pure function
        offset = wide.hand_start_of(wide.start) - home
        assert (np.abs(offset) <= [0.1, 0.1, 0.05]).all()
        hands.append(wide.start_observation[:3])
    assert np.ptp(np.array(hands), 0)[:2].min() > 0.1  # the hand's start spreads over most of the box
    np.testing.assert_array_equal(plain.hand_start_of(plain.start), home)  # hand_start=0: MetaWorld's own start
    expert = tasks.expert("metaworld/drawer-open")(wide)
    wide.set_variation(5)
    wide.reset()
    while True:
        _, _, terminated, truncated, info = wide.step(expert.act())
        if terminated or truncated:
            break
    assert info["success"]
    with pytest.raises(ValueError, match=r"hand_start=0.5 m is outside \[0, 0.15\]"):
        tasks.make_sim("metaworld/drawer-open", hand_start=0.5)
    for c in (plain, wide, again):
        c.close()


def test_default_max_steps_per_task(mw):
    from tasks.envs.metaworld import DEFAULT_MAX_STEPS

    assert DEFAULT_MAX_STEPS == {"bin-picking": 300}
    assert [tasks.make_sim(f"metaworld/{t}", image_size=16).max_steps for t in ("bin-picking", "hammer")] == [300, 200]
    assert tasks.make_sim("metaworld/bin-picking", image_size=16, max_steps=120).max_steps == 120


def test_nan_action_holds_the_hand_and_the_grip(mw):
    core = tasks.make_sim("metaworld/bin-picking", image_size=16)
    core.set_variation(0)
    core.reset()
    for _ in range(5):
        core.step(np.array([0.0, 0.0, 0.0, 1.0]))  # close the gripper
    before = core.env_obs[:4].copy()
    _, _, _, _, info = core.step(np.array([1.0, np.nan, 0.0, -1.0]))
    assert info["safety"].rejected and info["safety_violation"] and core.safety.counts["nonfinite"] == 1
    assert core._last_command.tolist() == [0.0, 0.0, 0.0, 1.0]  # no displacement, the grip kept
    np.testing.assert_allclose(core.env_obs[:3], before[:3], atol=5e-3)
    _, _, _, _, info = core.step(np.array([3.0, 0.0, 0.0, 0.0]))
    assert info["safety"].delta_clipped and core._last_command[0] == 1.0
    core.close()


@pytest.mark.slow
def test_batched_expert_collection_in_workers(mw, tmp_path):
    from mvp_tr.data import collect_task_demos

    ds = collect_task_demos("metaworld/drawer-open", 2, image_size=16, seed=0, data_root=tmp_path, progress=False,
                            num_envs=2)
    assert len(ds) == 2 and ds.root.name == "metaworld.drawer-open-wrist-16px-seed0-envs2"
    assert all(bool(ds.episode(i)["next", "success"][-1]) for i in range(2))


@pytest.mark.slow
def test_compare_runs_end_to_end_on_drawer_open(mw, tmp_path):
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    run_dir = tmp_path / "run"
    out = subprocess.run([sys.executable, "-m", "recipes.compare", "task=metaworld/drawer-open",
                          "encoders=[oracle_state,mae_vit_tiny:random]", "demos=3", "variations=2", "image_size=32", "seed=0",
                          "bc.epochs=30", "bc.warmup_epochs=3", "progress=false", f"data_root={tmp_path / 'data'}",
                          f"hydra.run.dir={run_dir}"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads((run_dir / "results.json").read_text())
    assert res["task"] == "metaworld/drawer-open" and res["variations"] == 2 and res["demos"] == 3
    enc = res["encoders"]["mae_vit_tiny:random"]
    assert len(enc["successes"]) == 2 and enc["bc_final_loss"] < enc["bc_first_loss"]
    assert res["encoders"]["oracle_state"]["feature_dim"] == 21
    assert (tmp_path / "data" / "demos" / "metaworld.drawer-open-wrist-32px-seed0" / "meta.json").exists()
