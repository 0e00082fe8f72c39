"""The oracle_state contender: every simulated task declares its privileged state; the same
controller and BC on it (no pixels) is a contender of recipes.compare like any encoder."""

import json

import numpy as np
import pytest
import torch

import tasks
from mvp_tr.bc.saved import read_policy_config
from mvp_tr.core.keys import ORACLE
from mvp_tr.study.contenders import check_oracle, preflight, resolve_encoders
from mvp_tr.core import keys
from mvp_tr.core.errors import UserError
from mvp_tr.study.compare import run_compare


@pytest.mark.parametrize("task", tasks.list_tasks())
def test_every_simulated_task_declares_its_privileged_state_and_the_env_emits_it(task):
    cls = tasks.task_class(task)
    assert cls.privileged_names and len(set(cls.privileged_names)) == len(cls.privileged_names)
    env = tasks.make_env(task, image_size=16, seed=0)
    try:
        spec = env.observation_spec[keys.PRIVILEGED]
        assert spec.shape == (len(cls.privileged_names),) and spec.dtype == torch.float32
        env.set_variation(3)
        first = env.reset()[keys.PRIVILEGED].clone()
        td = env.rollout(4, policy=tasks.expert(task)(env))
        priv = td[keys.PRIVILEGED]
        assert priv.shape == (td.shape[0], len(cls.privileged_names)) and torch.isfinite(priv).all()
        assert torch.equal(priv[0], first)                 # a fixed variation: the same start state
        assert not torch.equal(priv[-1], priv[0])          # the TCP (or fingertip) moved: it is the live state
        env.set_variation(3)
        assert torch.equal(env.reset()[keys.PRIVILEGED], first)
    finally:
        env.close()


def test_the_privileged_state_is_what_the_expert_reads():
    env = tasks.make_env("reach_block", image_size=16, seed=0)
    env.set_variation(5)
    td = env.reset()
    core = env.core
    names = dict(zip(core.privileged_names, td[keys.PRIVILEGED].tolist()))
    np.testing.assert_allclose([names["top_x"], names["top_y"], names["top_z"]], core.block_top(), atol=1e-6)
    np.testing.assert_allclose([names["tcp_x"], names["tcp_y"], names["tcp_z"]], core.tcp_pos(), atol=1e-6)
    env.close()


def test_oracle_on_a_task_without_privileged_state_is_one_error_naming_it(monkeypatch):
    monkeypatch.setattr(tasks.task_class("pick_cube"), "privileged_names", ())
    with pytest.raises(UserError, match="task 'pick_cube' declares none"):
        check_oracle("pick_cube", resolve_encoders([ORACLE, "scratch_convnet"]))
    check_oracle("pick_cube", resolve_encoders(["scratch_convnet"]))  # nobody asked for it: fine


def test_oracle_takes_no_weights_and_preflight_names_it():
    with pytest.raises(UserError, match="has no weights"):
        resolve_encoders(["oracle_state:/some/file.pth"])
    (note,) = preflight(resolve_encoders([ORACLE]))
    assert "privileged state" in note and "no pixels" in note


def test_oracle_trains_on_privileged_state_and_is_evaluated_like_any_contender(tmp_path):
    res = run_compare(task="reach_block", encoders=[ORACLE, "mae_vit_tiny:random"], demos=3, variations=2, seed=0,
                      camera="wrist", image_size=32, run_dir=tmp_path / "run", data_root=str(tmp_path / "data"),
                      bc={"epochs": 60, "warmup_epochs": 5, "batch_size": 64}, progress=False, echo=lambda s: None)
    e = res["encoders"][ORACLE]
    assert e["name"] == ORACLE and e["family"] == "oracle" and e["feature_dim"] == 6
    assert e["bc_final_loss"] < e["bc_first_loss"] / 5 and len(e["successes"]) == 2
    saved = read_policy_config(tmp_path / "run" / "policies" / ORACLE)
    assert saved["meta"]["encoder"] == ORACLE
    report = (tmp_path / "run" / "report.md").read_text()
    assert f"| {ORACLE} |" in report and f"{ORACLE} − mae_vit_tiny:random = " in report
    assert "McNemar" not in report  # one visual model: nothing to test it against (the bound is no contender)
    assert json.loads((tmp_path / "run" / "results.json").read_text())["encoders"][ORACLE]["successes"] == e["successes"]
    # deploy: the bound reads object poses no robot has; a run's other models still deploy
    from mvp_tr.deploy.policies import find_policies

    assert [p.alias for p in find_policies(tmp_path / "run")] == ["mae_vit_tiny:random"]
    with pytest.raises(UserError, match="privileged state"):
        find_policies(tmp_path / "run", aliases=[ORACLE])


def test_oracle_on_demos_recorded_without_privileged_state_says_to_collect_again(tmp_path):
    from mvp_tr.data import EpisodeWriter
    from mvp_tr.data.demos import demo_dir

    root = demo_dir("reach_block", ["wrist"], 16, 0, data_root=tmp_path)
    env = tasks.make_env("reach_block", image_size=16, seed=0)
    with EpisodeWriter(root, meta={"task": "reach_block", "cameras": ["wrist"], "image_size": 16, "seed": 0,
                                   "source": "scripted expert"}) as w:
        td = env.rollout(env.max_steps, policy=tasks.expert("reach_block")(env), break_when_any_done=True)
        w.add(td.exclude(keys.PRIVILEGED, keys.next_key(keys.PRIVILEGED)))
    env.close()
    with pytest.raises(UserError, match="hold no privileged state.*remove that folder"):
        run_compare(task="reach_block", encoders=[ORACLE], demos=1, variations=1, seed=0, camera="wrist",
                    image_size=16, run_dir=tmp_path / "run", data_root=str(tmp_path), progress=False,
                    echo=lambda s: None)
