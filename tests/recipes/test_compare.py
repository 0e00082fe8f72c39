"""recipes.compare end to end on a tiny config, one clear error for each bad input, weights checked before any work."""

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mvp_tr.core.errors import UserError
from mvp_tr.study.contenders import preflight, resolve_encoders
from mvp_tr.study.compare import run_compare
from tests import ROOT


def _compare(*overrides, cwd, env=None):
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", **(env or {})}
    return subprocess.run([sys.executable, "-m", "recipes.compare", *overrides], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("compare")
    run_dir = tmp / "run"
    out = _compare("task=reach_block", "encoders=[mae_vit_tiny:random,scratch_convnet]", "demos=2", "variations=3",
                   "seed=1", "bc.epochs=150", "bc.warmup_epochs=10", "bc_end_to_end.epochs=1", "bc_end_to_end.warmup_epochs=0", "progress=false",
                   f"data_root={tmp / 'data'}", f"hydra.run.dir={run_dir}", cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    return run_dir, out


def test_compare_logs_bc_curves_and_success_through_torchrls_csv_logger(tiny_run):
    run_dir, _ = tiny_run
    scalars = run_dir / "logs" / "compare" / "scalars"
    res = json.loads((run_dir / "results.json").read_text())
    for alias, e in res["encoders"].items():
        loss = [line.split(",") for line in (scalars / "bc" / alias / "loss.csv").read_text().split()]
        epochs = 150 if alias == "mae_vit_tiny:random" else 1
        assert [int(step) for step, _ in loss] == list(range(1, epochs + 1))  # one point per epoch
        assert float(loss[-1][1]) == pytest.approx(e["bc_final_loss"], rel=1e-6)
        assert len((scalars / "bc" / alias / "lr.csv").read_text().split()) == epochs
        success = [line.split(",") for line in (scalars / "eval" / alias / "success.csv").read_text().split()]
        assert [(int(k), float(v) == 1.0) for k, v in success] == list(enumerate(e["successes"]))


def test_compare_writes_results_report_and_plot(tiny_run):
    run_dir, out = tiny_run
    assert out.stdout.strip().splitlines()[-1] == str(run_dir)
    res = json.loads((run_dir / "results.json").read_text())
    assert res["task"] == "reach_block" and res["demos"] == 2 and res["variations"] == 3 and res["seed"] == 1
    assert set(res["encoders"]) == {"mae_vit_tiny:random", "scratch_convnet"}
    for alias, e in res["encoders"].items():
        assert len(e["successes"]) == 3 and all(isinstance(s, bool) for s in e["successes"])
        assert e["success_rate"] == pytest.approx(sum(e["successes"]) / 3)
        lo, hi = e["ci95"]
        assert 0 <= lo <= e["success_rate"] <= hi <= 1
        assert (run_dir / "policies" / alias / "config.json").exists()
    mae = res["encoders"]["mae_vit_tiny:random"]
    assert mae["bc_final_loss"] < mae["bc_first_loss"] / 10  # BC on real ReachBlock expert demos
    assert mae["name"] == "mae_vit_tiny" and "random" in mae["weights"] and "pretrained" not in mae["weights"]
    assert "random" in res["encoders"]["scratch_convnet"]["weights"]
    assert mae["weights_file"] is None and res["notes"]["scratch_convnet weights file"] == "none (random init)"
    assert "| mae_vit_tiny:random |" in (run_dir / "report.md").read_text()
    assert (run_dir / "success.png").read_bytes()[:4] == b"\x89PNG"


def test_compare_reuses_demos_and_feature_cache(tiny_run, tmp_path):
    run_dir, _ = tiny_run
    data = run_dir.parent / "data"
    before = {p: p.stat().st_mtime_ns for p in data.rglob("*") if p.is_file()}
    run2 = tmp_path / "run2"
    out = _compare("task=reach_block", "encoders=[mae_vit_tiny:random]", "demos=2", "variations=1", "seed=1",
                   "bc.epochs=2", "bc.warmup_epochs=0", "progress=false", f"data_root={data}", f"hydra.run.dir={run2}", cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    after = {p: p.stat().st_mtime_ns for p in data.rglob("*") if p.is_file() and p in before}
    changed = [str(p) for p in before if after.get(p) != before[p] and not p.name.endswith(".lock")]
    assert not changed, changed  # demos and cached features were reused, not rewritten


def test_compare_val_split_is_recorded_and_says_so(tiny_run, tmp_path):
    run_dir, _ = tiny_run
    run = tmp_path / "val"
    # two simulator workers (eval_envs=2): variations 0-1, then 2 alone
    out = _compare("task=reach_block", "encoders=[mae_vit_tiny:random]", "demos=2", "split=val", "variations=3",
                   "eval_envs=2", "seed=1", "bc.epochs=2", "bc.warmup_epochs=0", "progress=false", f"data_root={run_dir.parent / 'data'}",
                   f"hydra.run.dir={run}", cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads((run / "results.json").read_text())
    assert res["split"] == "val" and res["variations"] == 3 and res["eval_envs"] == 2
    assert len(res["encoders"]["mae_vit_tiny:random"]["successes"]) == 3
    report = (run / "report.md").read_text().splitlines()
    assert report[2].startswith("> **VALIDATION SPLIT** (9 fixed positions off the test grid, variation ids 16-24)")
    assert "VALIDATION SPLIT" in out.stdout and "not test results" in out.stdout
    assert json.loads((run_dir / "results.json").read_text())["split"] == "test"
    assert "VALIDATION" not in (run_dir / "report.md").read_text()


def test_cli_error_is_one_line(tmp_path):
    out = _compare("task=reach_blok", f"data_root={tmp_path}", f"hydra.run.dir={tmp_path / 'run'}", cwd=ROOT)
    assert out.returncode == 2, (out.stdout[-2000:], out.stderr[-2000:])
    err = out.stderr.strip().splitlines()
    assert err == [err[-1]] and err[-1].startswith("error: unknown task 'reach_blok'"), err[-5:]
    assert not (tmp_path / "run").exists()  # nothing written: Hydra's own run dir is removed too
    kept = tmp_path / "resumed"
    kept.mkdir()
    (kept / "results.json").write_text("{}")
    out = _compare("task=reach_blok", f"data_root={tmp_path}", f"hydra.run.dir={kept}", cwd=ROOT)
    assert out.returncode == 2 and (kept / "results.json").read_text() == "{}"  # a dir with work in it stays


def _outputs(run_dir):
    """Every file of a run dir but Hydra's own (``.hydra/``, the job's log): what a run wrote."""
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in sorted(run_dir.rglob("*"))
            if p.is_file() and ".hydra" not in p.parts and p.suffix != ".log"}


def test_a_run_dir_holds_one_config(tiny_run, tmp_path):
    """A rerun with another config into a finished run dir is one error line, exit 2, nothing changed;
    overwrite=true replaces it whole (the policy of the encoder it no longer has goes); recipes.deploy
    refuses a policies/<alias> its results.json does not list."""
    import shutil

    from mvp_tr.deploy.policies import find_policies

    src, _ = tiny_run
    run = tmp_path / "run"
    shutil.copytree(src, run)
    before = _outputs(run)
    other = ["task=reach_block", "encoders=[mae_vit_tiny:random]", "demos=2", "variations=1", "seed=1", "bc.epochs=2",
             "bc.warmup_epochs=0", "progress=false", f"data_root={src.parent / 'data'}", f"hydra.run.dir={run}"]
    out = _compare(*other, cwd=ROOT)
    assert out.returncode == 2, (out.stdout[-2000:], out.stderr[-2000:])
    err = out.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {run} holds the outputs of another config (logs, policies, "
                                               "report.md, results.json, run.json, success.png; config_hash "), err
    assert err[0].endswith("give another run dir (hydra.run.dir=...), or pass overwrite=true to replace its outputs "
                           "whole")
    assert _outputs(run) == before  # nothing changed, the stale-prone policies included

    out = _compare(*other, "overwrite=true", cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads((run / "results.json").read_text())
    assert list(res["encoders"]) == ["mae_vit_tiny:random"] and res["variations"] == 1
    assert sorted(p.name for p in (run / "policies").iterdir()) == ["mae_vit_tiny:random"]  # scratch_convnet: gone
    assert sorted(p.name for p in run.iterdir()) == [".hydra", "compare.log", "logs", "policies", "report.md",
                                                      "results.json", "run.json", "success.png"]
    assert "overwrite=true" in (run / ".hydra" / "overrides.yaml").read_text()  # this run's own Hydra record
    assert json.loads((run / "run.json").read_text())["config_hash"] == res["config_hash"]

    # a folder from before this check: the old config's policy left beside the new results
    shutil.copytree(src / "policies" / "scratch_convnet", run / "policies" / "scratch_convnet")
    assert [p.alias for p in find_policies(run)] == ["mae_vit_tiny:random"]
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    out = subprocess.run([sys.executable, "-m", "recipes.deploy", f"policy={run}", "alias=scratch_convnet",
                          "robot=xarm7", f"hydra.run.dir={tmp_path / 'deploy'}"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2, (out.stdout[-2000:], out.stderr[-2000:])
    err = out.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {run / 'policies' / 'scratch_convnet'} is not a model of "
                                               f"{run / 'results.json'} (it lists ['mae_vit_tiny:random'])"), err
    with pytest.raises(UserError, match="is not a model of"):  # named by its file too
        find_policies(run / "policies" / "scratch_convnet" / "config.json")


@pytest.mark.parametrize("marker, whose", [
    ({"config_hash": "0123456789abcdef"}, "config_hash 0123456789abcdef"),  # a run of another config that stopped
    (None, "an unrecorded config: no run.json, no config_hash in results.json"),  # policies/ alone (an older run)
])
def test_partial_outputs_of_another_config_are_refused_before_any_work(tmp_path, marker, whose):
    run = tmp_path / "run"
    (run / "policies" / "old").mkdir(parents=True)
    (run / "policies" / "old" / "policy.pt").write_bytes(b"")
    if marker is not None:
        (run / "run.json").write_text(json.dumps(marker))
    args = dict(task="reach_block", encoders=["mae_vit_tiny:random"], demos=1, variations=1, seed=0, camera="wrist",
                image_size=64, run_dir=run, data_root=str(tmp_path / "data"), progress=False, echo=lambda *_: None)
    with pytest.raises(UserError, match=rf"^{run} holds the outputs of another config \(policies(, run.json)?; "
                                        rf"{whose}; this run's: [0-9a-f]{{16}}\)\. A run folder holds one config"):
        run_compare(**args)
    assert not (tmp_path / "data").exists() and sorted(p.name for p in run.rglob("*")) == \
        sorted(["policies", "old", "policy.pt"] + (["run.json"] if marker else []))


def test_only_user_mistakes_become_one_line(capsys):
    from mvp_tr.core.checkpoint import CheckpointError
    from recipes.cli import user_errors

    for err in (UserError("demos must be a positive integer, got 0"), CheckpointError("/x.pth is truncated")):
        with pytest.raises(SystemExit) as exit_info, user_errors():
            raise err
        assert exit_info.value.code == 2 and capsys.readouterr().err == f"error: {err}\n"
    for bug in (ValueError("internal"), KeyError("internal"), FileNotFoundError("internal")):
        with pytest.raises(type(bug)), user_errors():  # a bug keeps its traceback
            raise bug
    assert capsys.readouterr().err == ""


def test_an_internal_value_error_keeps_its_traceback(tmp_path):
    code = ("import sys\nimport mvp_tr.study.compare as p\n"
            "def bug(**kw):\n    raise ValueError('internal bug')\n"
            f"p.run_compare = bug\nsys.argv = ['compare', 'hydra.run.dir={tmp_path / 'run'}']\n"
            "from recipes.compare import main\nmain()\n")
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "HYDRA_FULL_ERROR": "1"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, (out.stdout[-2000:], out.stderr[-2000:])
    assert "Traceback" in out.stderr and "ValueError: internal bug" in out.stderr
    assert "error: internal" not in out.stderr


@pytest.mark.parametrize("change, message", [
    ({"task": "reach_blok"}, "unknown task 'reach_blok'"),
    ({"encoders": ["mae_vit_tinny"]}, "unknown encoder 'mae_vit_tinny'"),
    ({"demos": 0}, "demos must be a positive integer"),
    ({"variations": 17}, r"variations must be an integer in \[1, 16\]"),
    ({"split": "val", "variations": 10}, r"variations must be an integer in \[1, 9\]"),
    ({"split": "train"}, r"split must be one of \['test', 'val'\]"),
    ({"camera": "head"}, "unknown camera 'head'"),
    ({"seed": "0"}, "seed must be an integer"),
    ({"image_size": 8}, r"image_size=8 must be an int in \[16, 1024\]"),
    ({"bc": {"epoch": 3}}, r"bc has unknown option\(s\) \['epoch'\]"),
    ({"bc": {"lr": 0.0}}, "bc: bc.lr must be > 0"),
    ({"encoder_defs": {"x": {"name": "mae_vit_tiny", "weights": "random", "pool": 1}}, "encoders": ["x"]},
     r"x: unknown option\(s\) \['pool'\]"),
    ({"encoders": ["scratch_convnet:published"]}, "scratch_convnet has no published weights"),
    ({"encoders": ["mae_vit_tiny:/nowhere/enc.pth"]}, "weights file /nowhere/enc.pth does not exist"),
    ({"env_cfg": {"robot": "menagerie", "menagerie_path": "/nowhere"}}, "robot='menagerie' found no"),
    ({"device": "gpu"}, "device='gpu' is unknown"),
    pytest.param({"device": "cuda"}, "visible CUDA device", marks=pytest.mark.skipif(
        __import__("torch").cuda.is_available(), reason="CUDA is visible here")),
])
def test_bad_input_gets_one_clear_error_before_any_work(change, message, tmp_path):
    args = dict(task="reach_block", encoders=["mae_vit_tiny:random"], demos=1, variations=1, seed=0,
                camera="wrist", image_size=64, run_dir=tmp_path / "run", data_root=str(tmp_path), progress=False)
    with pytest.raises(UserError, match=message):
        run_compare(**{**args, **change})
    assert not any(tmp_path.rglob("episode_*")) and not any(tmp_path.rglob("*.pt"))


def test_encoders_must_be_a_list():
    with pytest.raises(UserError, match="must be a list"):
        resolve_encoders("m")  # what an unquoted, shell-globbed 'encoders=[...]' turns into
    assert [c.weights for c in resolve_encoders(["scratch_resnet18", "mae_vit_small", "mae_vit_tiny:/x.pth"])] \
        == ["random", "published", "/x.pth"]
    with pytest.raises(UserError, match="twice"):
        resolve_encoders(["mae", "mae"])


def _compare_yaml():
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.load(ROOT / "recipes" / "conf" / "compare.yaml"))


def test_recipe_aliases_mean_what_the_registry_means():
    """``mae`` is MVP's published encoder in the recipes as in create_encoder; the project's own is ``mae_sim``."""
    from encoders import resolve_name

    conf = _compare_yaml()
    assert conf["encoders"] == ["oracle_state", "mae_sim", "mae_sim_random", "scratch_convnet"]
    defs = conf["encoder_defs"]
    for alias in ("mae", "clip", "imagenet", "r3m"):
        (c,) = resolve_encoders([alias], defs)
        assert resolve_name(c.name) == resolve_name(alias) and c.weights == "published", alias
    assert resolve_name("mae") == "mae_vit_base.mvp_ego"
    sim, sim_random = resolve_encoders(["mae_sim", "mae_sim_random"], defs)
    assert (sim.name, sim.weights) == ("mae_vit_tiny_112", "sim")
    assert (sim_random.name, sim_random.weights) == ("mae_vit_tiny_112", "random")
    for alias in ("mae_sim", "mae_sim_random"):  # no second meaning in the registry
        with pytest.raises(ValueError, match="unknown encoder"):
            resolve_name(alias)


def test_missing_weights_fail_at_once_naming_every_file(tmp_path):
    """Offline on a fresh machine: one line naming each missing file, its URL and where to place it;
    the sim MAE is not missing (it is built later), and nothing was collected or pre-trained."""
    from encoders import get_cfg

    home, data = tmp_path / "home", tmp_path / "data"
    out = _compare("encoders=[mae_sim,mae,clip,r3m]", f"data_root={data}",
                   f"hydra.run.dir={tmp_path / 'run'}", "progress=false", cwd=ROOT, env={"MVP_TR_HOME": str(home)})
    assert out.returncode == 2, (out.stdout[-2000:], out.stderr[-2000:])
    err = out.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: 3 weight file(s) missing and downloads are off"), err[-5:]
    for alias, name in (("mae", "mae"), ("clip", "clip"), ("r3m", "r3m")):
        cfg = get_cfg(name)
        assert f"{alias} ({cfg.name}): {cfg.url} -> {home / 'weights' / cfg.file}" in err[0]
    assert "mae_sim" not in err[0]
    assert not data.exists()  # no demos, no feature cache
    assert not any(p.is_file() for p in (home / "pretrained").rglob("*"))  # no pre-training started


def test_preflight_says_the_sim_mae_will_be_built_and_trusts_only_a_finished_one(tmp_path, monkeypatch):
    import json

    import torch

    import mvp_tr.mae.engine as engine
    from mvp_tr.core.checkpoint import atomic_save, save_state_dict_file
    from mvp_tr.mae.sim import mae_sim_file, shipped_record

    monkeypatch.setenv("MVP_TR_HOME", str(tmp_path))
    monkeypatch.delenv("MVP_TR_BUILD_MAE_SIM", raising=False)
    monkeypatch.setattr(engine, "pretrain", lambda *a, **k: pytest.fail("the preflight must not pre-train"))
    choices = resolve_encoders(["mae_sim"], _compare_yaml()["encoder_defs"])
    dest = mae_sim_file()
    assert dest.parent == tmp_path / "pretrained"
    (note,) = preflight(choices)  # the package ships this configuration's build: it is installed, not pre-trained
    assert f"the shipped sim MAE (sha256 {shipped_record()['sha256'][:12]}…) is installed at {dest}" in note
    monkeypatch.setenv("MVP_TR_BUILD_MAE_SIM", "1")  # the switch that pre-trains it here instead
    (note,) = preflight(choices)
    assert "not built yet" in note and "4 epochs" in note and str(dest) in note

    def export(epochs):  # an export's header as engine.export_encoder writes it
        meta = {"description": f"pretrained here on 12,000 sim frames, {epochs:g} epochs", "epochs": epochs,
                "steps": int(93 * epochs), "frames": 12000}
        save_state_dict_file({"w": torch.zeros(1)}, dest.with_suffix(".safetensors"),
                             metadata={"meta": json.dumps(meta)})
        atomic_save({"model": {"w": torch.zeros(1)}, "meta": meta}, dest)

    export(2.41)  # cut short by a time limit (an older version cached such runs)
    assert "not built yet" in preflight(choices)[0]
    export(4.0)
    assert preflight(choices) == [f"mae_sim (mae_vit_tiny_112): sim MAE, cached at {dest} "
                                  "(pretrained here on 12,000 sim frames, 4 epochs)"]
    bad = resolve_encoders(["x"], {"x": {"name": "mae_vit_small", "weights": "sim"}})
    with pytest.raises(UserError, match="do not fit mae_vit_small.mvp_hoi; use them with name mae_vit_tiny_112"):
        preflight(bad)


def _tiny_mae_sim(time_limit_min=None):
    from mvp_tr.mae.data import DataConfig
    from mvp_tr.mae.config import PretrainConfig, mae_sim_model_config

    # the sim MAE's architecture (so it loads into mae_vit_tiny_112) on 8 rendered frames, 2 steps per epoch
    return PretrainConfig(model=mae_sim_model_config(), data=DataConfig(sim_frames=8, sim_size=112, num_workers=0),
                          epochs=2, batch_size=4, amp="fp32", logger="none", progress=False, vis_images=0,
                          time_limit_min=time_limit_min)


def test_a_time_limited_sim_mae_build_is_resumed_to_the_end_before_it_is_cached(tmp_path, monkeypatch):
    import mvp_tr.mae.sim as mae_pkg
    from mvp_tr.mae.engine import pretrain

    monkeypatch.setenv("MVP_TR_HOME", str(tmp_path))
    monkeypatch.setattr(mae_pkg, "_mae_sim_config", lambda: _tiny_mae_sim(time_limit_min=0.0))
    dest = mae_pkg.mae_sim_file()
    # an older version cached a run its time limit cut short: one step of four
    cut = pretrain(_tiny_mae_sim(time_limit_min=0.0), dest.parent / f"run_{dest.stem}", echo=lambda *_: None)
    assert cut["steps"] == 1
    for src, dst in ((Path(cut["encoder"]), dest), (Path(cut["encoder"]).with_suffix(".safetensors"),
                                                    dest.with_suffix(".safetensors"))):
        dst.write_bytes(src.read_bytes())
    assert not mae_pkg.mae_sim_info()["finished"]
    assert mae_pkg.mae_sim_path(progress=False) == dest
    info = mae_pkg.mae_sim_info()
    assert info["finished"] and info["steps"] == 4 and info["epochs"] == 2.0  # resumed past the time limit


def test_report_names_the_sim_mae_file_and_that_it_finished(tiny_run, tmp_path, monkeypatch):
    import mvp_tr.mae.sim as mae_pkg

    monkeypatch.setattr(mae_pkg, "_mae_sim_config", _tiny_mae_sim)
    data = tiny_run[0].parent / "data"
    res = run_compare(task="reach_block", encoders=["mae_sim"], encoder_defs=_compare_yaml()["encoder_defs"], demos=2,
                      variations=1, seed=1, camera="wrist", image_size=224, run_dir=tmp_path / "run",
                      bc={"epochs": 2, "warmup_epochs": 0}, data_root=str(data), progress=False, echo=lambda *_: None)
    e = res["encoders"]["mae_sim"]
    dest = str(mae_pkg.mae_sim_file())
    assert e["name"] == "mae_vit_tiny_112" and e["weights_file"] == dest
    assert e["pretraining"] == {"frames": 8, "epochs": 2.0, "schedule_epochs": 2, "finished": True}
    report = (tmp_path / "run" / "report.md").read_text()
    assert "sim MAE, full schedule (2 of 2 epochs): local file" in report and dest in report


def test_controller_init_depends_on_the_seed_not_on_the_process_history(tiny_run, tmp_path):
    """Two contenders trained after different amounts of unrelated random draws are the same policy."""
    import torch

    from mvp_tr.study.compare import prepare_demos, train_contender

    data = tiny_run[0].parent / "data"
    dataset = prepare_demos("reach_block", 2, camera="wrist", image_size=224, seed=1, data_root=str(data),
                            progress=False)
    (choice,) = resolve_encoders(["mae_vit_tiny:random"])
    states = []
    for i, history in enumerate((0, 1)):
        torch.manual_seed(123 + history)  # what ran before differs (another contender, a file read ...)
        contender, _ = train_contender(choice, dataset, camera="wrist", controller={"hidden": [32]},
                                       bc={"epochs": 1, "warmup_epochs": 0, "seed": 1}, bc_end_to_end={}, out_dir=tmp_path / str(i),
                                       cache_root=str(data / "features"), progress=False)
        states.append({k: v.clone() for k, v in contender.policy.state_dict().items()})
    assert states[0].keys() == states[1].keys()
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_device_reaches_encoder_policy_and_rollout_with_cuda_patched_away(tiny_run, tmp_path, monkeypatch):
    """device=cuda with CUDA patched away (its device is the CPU here): the resolved device reaches the
    encoder build, results.json records it, and evaluation asks torchrl to cast each step's data to a
    policy that sits on another device than the env."""
    import torch
    from torchrl.envs import EnvBase

    import mvp_tr.study.compare as pipeline

    evaluate = importlib.import_module("mvp_tr.evaluate")  # the module: the name mvp_tr.evaluate is the API function

    seen = {}
    monkeypatch.setattr(pipeline, "resolve_device", lambda d: (seen.setdefault("asked", d), torch.device("cpu"))[1])
    real_build = pipeline.build_encoder
    monkeypatch.setattr(pipeline, "build_encoder",
                        lambda c, **kw: (seen.setdefault("encoder_device", kw["device"]), real_build(c, **kw))[1])
    monkeypatch.setattr(evaluate, "_device_of", lambda policy: torch.device("cuda"))  # "the policy is on the GPU"
    casts, real_rollout = [], EnvBase.rollout

    def rollout(self, *a, **kw):
        casts.append(kw.get("auto_cast_to_device"))
        return real_rollout(self, *a, **{**kw, "auto_cast_to_device": False})

    monkeypatch.setattr(EnvBase, "rollout", rollout)
    data = tiny_run[0].parent / "data"
    res = run_compare(task="reach_block", encoders=["mae_vit_tiny:random"], demos=2, variations=1, seed=1,
                      camera="wrist", image_size=224, run_dir=tmp_path / "run", data_root=str(data), progress=False,
                      bc={"epochs": 1, "warmup_epochs": 0}, device="cuda")
    assert seen == {"asked": "cuda", "encoder_device": torch.device("cpu")} and res["device"] == "cpu"
    assert casts == [True]


def test_probe_trains_on_one_object_and_reports_every_probe_apart(tmp_path):
    """recipes.probe: allegro_reach trained on the yellow cube, every probe of probe.yaml evaluated model by
    model and written apart (results.json eval_sets, report.md's table, the recipe's last table)."""
    out = subprocess.run(
        [sys.executable, "-m", "recipes.probe", "encoders=[mae_vit_tiny:random]", "demos=2", "variations=1",
         "image_size=32", "bc.epochs=5", "bc.warmup_epochs=1", "progress=false", f"data_root={tmp_path / 'data'}",
         f"hydra.run.dir={tmp_path / 'run'}"],
        cwd=ROOT, env={**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}, capture_output=True, text=True,
        timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    assert results["task"] == "allegro_reach" and results["config"]["env_cfg"] == {"objects": "yellow_cube"}
    probes = {"wood_cube", "yellow_ball", "blue_cube", "yellow_cube_distractor"}
    assert set(results["eval_sets"]) == probes
    assert results["eval_sets"]["yellow_cube_distractor"]["env"] == [{"objects": "yellow_cube", "distractor": "green_cylinder"}]
    (alias,) = results["encoders"]
    for s in results["eval_sets"].values():
        assert len(s["encoders"][alias]["successes"]) == 1
    report = (tmp_path / "run" / "report.md").read_text()
    assert "## Evaluation sets" in report and all(p in report for p in probes)
    assert "wood_cube | yellow_ball | blue_cube | yellow_cube_distractor" in out.stdout
    assert any(d.name.startswith("allegro_reach-wrist-32px-seed0-env") for d in (tmp_path / "data" / "demos").iterdir())
