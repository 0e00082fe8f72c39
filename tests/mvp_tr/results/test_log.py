"""mvp_tr.results.log: torchrl's loggers for a run (get_logger), the success scalars, the rollout videos."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from mvp_tr.core.errors import UserError
from mvp_tr.evaluate import Trial, evaluate
from mvp_tr.results.log import log_trials, make_logger, trial_videos
from mvp_tr.testing import FakeReachEnv, fake_expert


def test_a_backend_that_is_unknown_or_not_installed_is_one_error(tmp_path, monkeypatch):
    with pytest.raises(UserError, match=r"logger.backend='nope' is unknown; choose one of \['csv', 'tensorboard'"):
        make_logger("nope", tmp_path, "x")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(UserError, match=r"the wandb logger needs wandb: pip install wandb"):
        make_logger("wandb", tmp_path, "x")
    assert make_logger("none", tmp_path, "x") is None


def test_success_per_variation_and_the_rate(tmp_path):
    log = make_logger("csv", tmp_path, "compare")
    trials = {"a": [Trial(variation=k, success=k % 2 == 0, steps=3, seconds=0.1) for k in range(4)]}
    log_trials(log, trials)
    scalars = tmp_path / "compare" / "scalars" / "eval" / "a"
    assert (scalars / "success.csv").read_text().split() == ["0,1.0", "1,0.0", "2,1.0", "3,0.0"]
    assert (scalars / "success_rate.csv").read_text().split() == ["0,0.5"]


def test_every_trial_is_a_video_through_torchrls_video_recorder(tmp_path):
    env = FakeReachEnv(seed=0)
    log = make_logger("csv", tmp_path, "compare", video=True)
    hook = trial_videos(log, ("observation", "image", "wrist"))
    trials = evaluate(env, {"expert": fake_expert(env)}, variations=2, progress=False, after_trial=hook)
    videos = sorted((tmp_path / "compare" / "videos").iterdir())
    assert [v.name.split(".")[0] for v in videos] == ["eval_expert_var00_0", "eval_expert_var01_1"]
    if videos[0].suffix == ".pt":  # no torchcodec here: the frames as a tensor
        frames = torch.load(videos[0], weights_only=True)
        assert frames.dtype == torch.uint8 and frames.shape[:2] == (1, trials["expert"][0].steps)


def test_a_logger_section_that_cannot_run_is_refused_before_any_work():
    from mvp_tr.results.log import check_logger

    check_logger({"backend": "csv", "video": True})
    with pytest.raises(UserError, match=r"logger has no option 'vidoe'; its options: backend, video"):
        check_logger({"vidoe": True})
    with pytest.raises(UserError, match=r"logger.video=true records the rollouts of one evaluation env"):
        check_logger({"video": True}, batched_or_remote=True)
