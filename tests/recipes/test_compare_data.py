"""recipes.compare data=<folder> (or dataset=): BC on a recorded dataset, offline action error on held-out episodes,
end to end through the CLI; the simulator's options refused; one clear error line for a bad dataset."""

import json

import pytest
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from mvp_tr.core.errors import UserError
from mvp_tr.study.offline import run_offline
from recipes.cli import check_overrides, user_errors
from recipes.compare import compare_kwargs, given_keys, offline_kwargs
from tests import ROOT
from tests.mvp_tr.study.test_offline import write_dataset
from tests.recipes.test_compare import _compare


@pytest.fixture(scope="module")
def offline_cli(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("compare_data")
    data = write_dataset(tmp / "episodes", 8, image_size=20, meta={"task": "fake_lab_reach"})
    args = (f"data={data}", "encoders=[mae_vit_tiny_112:random,scratch_convnet]", "seed=0", "bc.epochs=60",
            "bc.warmup_epochs=3", "bc_end_to_end.epochs=1", "bc_end_to_end.warmup_epochs=0", "offline.draws=500",
            "progress=false", f"data_root={tmp / 'cache'}", f"hydra.run.dir={tmp / 'run'}")
    out = _compare(*args, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    return tmp / "run", args, out


def test_compare_on_a_dataset_trains_every_encoder_and_reports_offline_action_error(offline_cli):
    run_dir, _, out = offline_cli
    lines = out.stdout.strip().splitlines()
    assert lines[-1] == str(run_dir)
    assert "**OFFLINE EVALUATION**" in out.stdout and "| mae_vit_tiny_112:random |" in out.stdout  # the table
    res = json.loads((run_dir / "results.json").read_text())
    # task, camera, image size and demo count are the dataset's, not the simulated defaults (reach_block, 224 px, 80)
    assert res["task"] == "fake_lab_reach" and res["image_size"] == 20 and res["camera"] == "wrist"
    assert res["demos"] == len(res["split"]["train_episodes"]) == 6 and len(res["split"]["heldout_episodes"]) == 2
    assert set(res["encoders"]) == {"mae_vit_tiny_112:random", "scratch_convnet"} and res["bootstrap_draws"] == 500
    for alias, e in res["encoders"].items():
        assert e["action_nmse"] > 0 and len(e["per_episode_mse"]) == 2
        assert (run_dir / "policies" / alias / "config.json").exists()
    assert (run_dir / "offline.png").read_bytes()[:4] == b"\x89PNG" and (run_dir / "report.md").exists()


def test_the_same_config_in_the_same_run_dir_is_not_recomputed(offline_cli, capsys):
    """The recipe's arguments, composed here and run in-process, hash as the CLI run's did."""
    run_dir, args, _ = offline_cli
    before = (run_dir / "results.json").stat().st_mtime_ns
    c, given = _config(*(a for a in args if not a.startswith("hydra.")))
    res = run_offline(**offline_kwargs(c, given), run_dir=run_dir, resume=c["resume"])
    assert "not recomputed" in capsys.readouterr().out and (run_dir / "results.json").stat().st_mtime_ns == before
    assert res["config_hash"] == json.loads((run_dir / "results.json").read_text())["config_hash"]


def test_a_bad_dataset_is_one_error_line_and_exit_code_2(tmp_path, capsys):
    c, given = _config(f"dataset={tmp_path / 'nowhere'}")
    with pytest.raises(SystemExit) as exit_, user_errors():  # what recipes.compare.run wraps it in
        run_offline(**offline_kwargs(c, given), run_dir=tmp_path / "run")
    assert exit_.value.code == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: dataset={tmp_path / 'nowhere'} does not exist: pass the folder of an episode dataset "
        "(`python -m recipes.convert`, `python -m recipes.record`)"]
    assert not (tmp_path / "run").exists()


def _config(*overrides) -> tuple[dict, set[str]]:
    with initialize_config_module("recipes.conf", version_base=None):
        c = OmegaConf.to_container(compose("compare", overrides=list(overrides)), resolve=True)
    return c, given_keys(overrides)


@pytest.mark.parametrize("override", ["split=val", "variations=3", "eval_sets={}", "+env.max_delta=0.05",
                                      "eval_envs=2", "robot=menagerie", "ray.workers=2"])
def test_the_simulators_options_are_refused_with_a_dataset(override):
    with pytest.raises(UserError, match=rf"^{override.lstrip('+').split('=')[0].split('.')[0]} choose\(s\) the simulated"):
        offline_kwargs(*_config("dataset=/x", override))


def test_only_the_given_task_demos_camera_and_size_override_the_datasets():
    kwargs = offline_kwargs(*_config("dataset=/x", "demos=5", "offline.heldout=0.3"))
    assert kwargs["data"] == "/x" and kwargs["demos"] == 5 and kwargs["heldout"] == 0.3 and kwargs["split_seed"] == 0
    assert kwargs["task"] is None and kwargs["camera"] is None and kwargs["image_size"] is None  # the dataset's
    kwargs = offline_kwargs(*_config("dataset=/x", "task=my_lab", "image_size=null", "camera=table"))
    assert (kwargs["task"], kwargs["image_size"], kwargs["camera"], kwargs["demos"]) == ("my_lab", None, "table", None)
    with pytest.raises(UserError, match="offline has unknown option"):
        offline_kwargs({**_config("dataset=/x")[0], "offline": {"heldout": 0.2, "folds": 5}}, set())
    with pytest.raises(UserError, match=r"recipes.compare has no option 'offline.folds'"):  # the schema's, first
        check_overrides("compare", ["dataset=/x", "+offline.folds=5"])


def test_the_studies_refuse_a_dataset():
    c, _ = _config("dataset=/x")
    with pytest.raises(UserError, match="only recipes.compare takes it"):
        compare_kwargs(c)
    assert compare_kwargs(_config()[0])["task"] == "reach_block"  # without one, compare is as before


def test_data_names_the_dataset_and_dataset_is_its_alias():
    """``compare data=<folder>`` is what a user types (pre-training's ``data`` group lives in its own folder,
    recipes/conf/pretrain, so compare's ``data`` is a plain key); ``dataset=`` means the same."""
    from recipes.compare import recorded_dataset

    for override in ("data=/data/mvp/pick_cube", "dataset=/data/mvp/pick_cube"):
        c, given = _config(override)
        assert recorded_dataset(c) == "/data/mvp/pick_cube"
        assert offline_kwargs(c, given)["data"] == "/data/mvp/pick_cube"
    assert recorded_dataset(_config("data=/x", "dataset=/x")[0]) == "/x"
    with pytest.raises(UserError, match="name two datasets"):
        recorded_dataset(_config("data=/x", "dataset=/y")[0])
    assert recorded_dataset(_config()[0]) is None
    check_overrides("compare", ["data=/x"])  # a plain key, not a config group
    with pytest.raises(UserError, match="only recipes.compare takes it"):
        compare_kwargs(_config("data=/x")[0])
