"""Demo collection and the evaluation protocol on a local two-worker Ray cluster (slow; the [ray] extra).

The Ray trials must equal the in-process protocol's, trial by trial; the Ray demos must be
successful expert episodes in the dataset format, reproducible for the same worker count.
"""

from __future__ import annotations

import functools

import pytest

from mvp_tr.core import keys
from mvp_tr.core.errors import UserError

ray = pytest.importorskip("ray", reason="Ray is the [ray] extra: pip install -e '.[ray]' -c constraints.txt")
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)  # a local two-worker cluster
    yield
    ray.shutdown()


def test_ray_demos_and_protocol_equal_the_in_process_ones(cluster, tmp_path):
    import tasks
    from mvp_tr.data import EpisodeDataset
    from mvp_tr.study.parallel import expert_policy, ray_collect_demos, ray_evaluate, task_env
    from mvp_tr.evaluate import Contender, evaluate_protocol

    steps = tasks.task_class("reach_block").default_max_steps
    make = functools.partial(task_env, "reach_block", ("wrist",), 32, {}, None, True)
    ds = ray_collect_demos(make, tmp_path / "demos", 3, num_workers=2, seed=0, max_steps=steps, progress=False,
                           meta={"task": "reach_block", "cameras": ["wrist"], "image_size": 32})
    assert len(ds) == 3 and ds.meta["ray_workers"] == 2
    frames = ds.frames()
    assert bool(frames[keys.NEXT_SUCCESS].any()) and bool((frames[keys.VARIATION] == -1).all())   # random resets
    assert "expert_action" not in frames.keys() and ds.images(0).shape[-1] == 32
    again = ray_collect_demos(make, tmp_path / "again", 3, num_workers=2, seed=0, max_steps=steps, progress=False)
    assert again.episode_fingerprints == ds.episode_fingerprints      # the same N workers: the same dataset
    assert len(EpisodeDataset(tmp_path / "demos")) == 3

    contenders = {"expert": Contender(expert_policy())}
    on_ray = ray_evaluate(functools.partial(task_env, "reach_block", ("wrist",), 32, {}, None, True), contenders,
                          variations=3, seed=0, max_steps=steps, num_workers=2, progress=False)
    env = tasks.make_env("reach_block", cameras=("wrist",), image_size=32, expert_actions=True)
    try:
        local = evaluate_protocol(env, contenders, variations=3, seed=0, progress=False)
    finally:
        env.close()
    assert [(t.variation, t.success, t.steps) for t in on_ray["expert"]] == \
        [(t.variation, t.success, t.steps) for t in local["expert"]]
    assert sum(t.success for t in on_ray["expert"]) >= 2


def test_ray_options_are_checked_before_any_work():
    from mvp_tr.study.compare import check_compare

    base = dict(task="reach_block", encoders=["mae_vit_tiny:random"], demos=1, variations=1, seed=0,
                camera="wrist", image_size=64, echo=lambda *_: None)
    with pytest.raises(UserError, match="leave collect_envs and eval_envs null"):
        check_compare(**base, eval_envs=2, ray={"workers": 2})
    with pytest.raises(UserError, match="ray.workers must be a positive integer"):
        check_compare(**base, ray={"workers": 0})
    with pytest.raises(UserError, match="unknown option"):
        check_compare(**base, ray={"nodes": 2})


def test_compare_with_ray_workers_end_to_end(cluster, tmp_path):
    """recipes.compare's ``ray.workers=2``: demos in their own ``-ray2`` folder, trials on the workers."""
    import json

    from mvp_tr.study.compare import run_compare

    kw = dict(task="reach_block", encoders=["mae_sim_random"], demos=2, variations=2, seed=0, camera="wrist",
              encoder_defs={"mae_sim_random": {"name": "mae_vit_tiny_112", "weights": "random"}},
              image_size=64, bc={"epochs": 2, "warmup_epochs": 0}, data_root=str(tmp_path / "data"), progress=False,
              echo=lambda *_: None)
    out = run_compare(**kw, run_dir=tmp_path / "ray", ray={"workers": 2, "address": None})
    assert [p.name for p in (tmp_path / "data" / "demos").iterdir()] == ["reach_block-wrist-64px-seed0-ray2"]
    assert out["config"]["ray_demos"] == 2 and len(out["encoders"]["mae_sim_random"]["successes"]) == 2
    assert json.loads((tmp_path / "ray" / "results.json").read_text())["config_hash"] == out["config_hash"]
