"""recipes.collect: records real ReachBlock expert demos at demo_dir(...), reuses them, clear errors."""

from __future__ import annotations

import os
import subprocess
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from hydra import compose, initialize_config_dir

from mvp_tr.core import keys as K
from mvp_tr.data import EpisodeDataset, demo_dir
from tests import ROOT as REPO

CONF = str(REPO / "recipes" / "conf")


def cfg(*overrides):
    with initialize_config_dir(version_base=None, config_dir=CONF):
        return compose("collect", overrides=["progress=false", *overrides])


def test_collect_command_writes_reusable_demos(tmp_path):
    data_root, run_dir = tmp_path / "demos", tmp_path / "run"
    cmd = [sys.executable, "-m", "recipes.collect", "task=reach_block", "demos=2", "image_size=32", "seed=3",
           f"data_root={data_root}", f"hydra.run.dir={run_dir}", "progress=false"]
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    expected = demo_dir("reach_block", ["wrist"], 32, 3, data_root=data_root)
    assert out.stdout.strip().splitlines()[-1] == str(expected)
    assert not list(run_dir.rglob("episode_*"))                 # demos live outside the run dir
    ds = EpisodeDataset(expected)
    assert len(ds) == 2 and ds.meta["task"] == "reach_block" and ds.meta["image_size"] == 32
    assert ds.meta["num_episodes"] == 2 and ds.meta["seed"] == 3
    for i in range(2):
        ep = ds.episode(i)
        assert bool(ep[K.NEXT_SUCCESS][-1]) and ep[K.image_key("wrist")].shape[1:] == (32, 32, 3)
        assert ep[K.ACTION].shape[-1] == 8 and ep[K.STATE].shape[-1] == 8

    from recipes.collect import run                            # same config, in-process: reused as is
    attempts = ds.meta["attempts"]
    again = run(cfg("demos=2", "image_size=32", "seed=3", f"data_root={data_root}"))
    assert again.fingerprint == ds.fingerprint
    assert EpisodeDataset(expected).meta["attempts"] == attempts
    more = run(cfg("demos=3", "image_size=32", "seed=3", f"data_root={data_root}"))
    assert len(more) == 3 and more.root == expected


@pytest.mark.parametrize("override, message", [
    ("demos=0", "demos must be a positive integer, got 0"),
    ("image_size=-4", r"image_size=-4 must be an int in \[16, 1024\]"),
    ("cameras=[]", "cameras must be a non-empty list"),
    ("cameras=[head]", "unknown camera 'head'"),
    ("max_attempts=0", "max_attempts must be a positive integer"),
    ("robot=ur5", "robot='ur5' is unknown"),
])
def test_bad_config_fails_before_the_simulator(tmp_path, override, message):
    from mvp_tr.core.errors import UserError
    from recipes.collect import run

    with pytest.raises(UserError, match=message):
        run(cfg(override, f"data_root={tmp_path}"))
    assert not any(tmp_path.iterdir())


def test_a_seed_of_the_wrong_type_is_refused_by_the_schema_as_it_is_composed(tmp_path):
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match=r"seed=0.5"):
        cfg("seed=0.5", f"data_root={tmp_path}")
    assert not any(tmp_path.iterdir())


def test_unknown_task_is_one_line(tmp_path, capsys):
    from recipes.collect import main

    with pytest.raises(SystemExit) as exit_info:                # the recipe body, without Hydra's argv parsing
        main.__wrapped__(cfg("task=nope", "demos=1", f"data_root={tmp_path}"))
    assert exit_info.value.code == 2
    message = capsys.readouterr().err.strip()
    assert message.startswith("error: unknown task 'nope'") and "\n" not in message


def test_demo_dir_is_keyed_by_task_cameras_size_seed(tmp_path):
    a = demo_dir("reach_block", ["wrist", "table"], 224, 0, data_root=tmp_path)
    assert a == demo_dir("reach_block", ("table", "wrist"), 224, 0, data_root=tmp_path)
    assert a.name == "reach_block-table+wrist-224px-seed0" and a.parent == tmp_path / "demos"
    others = {demo_dir("reach_block", ["wrist"], 224, 0, data_root=tmp_path),
              demo_dir("reach_block", ["wrist", "table"], 128, 0, data_root=tmp_path),
              demo_dir("reach_block", ["wrist", "table"], 224, 1, data_root=tmp_path),
              demo_dir("pick_sink", ["wrist", "table"], 224, 0, data_root=tmp_path)}
    assert a not in others and len(others) == 4
    assert demo_dir("reach_block", "wrist", 224, 0).parent.name == "demos"   # default: the user cache


# ---- batched collection: make_env(num_envs=N) with the expert inside each worker ---------------------
def test_expert_actions_env_passes_specs_and_solves_the_task():
    from torchrl.envs.utils import check_env_specs

    import tasks
    from tasks.envs.expert_actions import EXPERT_ACTION, copy_expert_action

    env = tasks.make_env("reach_block", image_size=32, seed=0, expert_actions=True)
    check_env_specs(env, seed=0)
    env.set_variation(2)
    td = env.rollout(env.max_steps, policy=copy_expert_action)
    assert td[K.NEXT_SUCCESS].any() and td[EXPERT_ACTION].shape == (td.shape[0], 8)
    assert (td["action"] == td[EXPERT_ACTION]).all()
    env.close()


def _states(ds):
    return [ds.episode(i)[K.STATE] for i in range(len(ds))]


@pytest.mark.parametrize("twice", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_collect_with_two_worker_processes(tmp_path, twice):
    from mvp_tr.data import collect_task_demos

    ds = collect_task_demos("reach_block", 3, image_size=32, seed=5, data_root=tmp_path / "a", num_envs=2,
                            progress=False)
    assert len(ds) == 3 and ds.meta["num_envs"] == 2 and ds.root.name.endswith("-envs2")
    for i in range(len(ds)):
        episode = ds.episode(i)
        assert episode[K.NEXT_SUCCESS][-1].item() and not episode["next", K.DONE][:-1].any()  # one episode each
    states = _states(ds)
    assert not all(s.shape == states[0].shape and (s == states[0]).all() for s in states[1:])  # distinct resets
    if twice:  # the same seed and num_envs give the same dataset
        again = collect_task_demos("reach_block", 3, image_size=32, seed=5, data_root=tmp_path / "b", num_envs=2,
                                   progress=False)
        for a, b in zip(states, _states(again)):
            assert a.shape == b.shape and (a == b).all()


def test_demos_recorded_under_other_task_defaults_are_refused_not_reused(tmp_path, monkeypatch):
    """meta.json records every setting of the env the demos came from; when the task's defaults change
    (a new marker size, a wider box), the old demos are one error naming the settings, not reused."""
    import json

    from mvp_tr.core.errors import UserError
    from mvp_tr.data import collect_task_demos

    ds = collect_task_demos("reach_block", 1, image_size=16, seed=0, data_root=tmp_path, progress=False)
    assert ds.meta["task_settings"]["robot_noise"] == 0.1 and ds.meta["task_settings"]["image_size"] == 16
    again = collect_task_demos("reach_block", 1, image_size=16, seed=0, data_root=tmp_path, progress=False)
    assert again.root == ds.root and len(again) == 1  # the same settings: reused
    meta_path = ds.root / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["task_settings"]["max_delta"] = 0.2  # as if recorded when the default was 0.2 rad per step
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(UserError, match=r"recorded with other settings \(max_delta=0\.2 there, 0\.1 now\).*delete the folder"):
        collect_task_demos("reach_block", 1, image_size=16, seed=0, data_root=tmp_path, progress=False)
    del meta["task_settings"]  # a dataset from before the settings were recorded: reused as before
    meta_path.write_text(json.dumps(meta))
    assert len(collect_task_demos("reach_block", 1, image_size=16, seed=0, data_root=tmp_path, progress=False)) == 1
