"""recipes.report reads every results.json through one check (mvp_tr.results.document.read_results): a damaged one,
or an output folder it cannot write, is one ``error:`` line and exit code 2, never a wrong number or a traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mvp_tr.core.errors import UserError
from mvp_tr.results.document import build_results, hashed_arguments, read_results, run_hash
from mvp_tr.results.groups import load_results
from recipes import report as report_recipe
from tests import ROOT

ARGUMENTS = {"task": "reach_block", "encoders": ["a", "b"], "demos": 2, "variations": 2, "seed": 0, "camera": "wrist",
             "bc": {"epochs": 3, "seed": 0}, "controller": {"hidden": None, "proj_dim": 128}}


def _results() -> dict:
    """What a compare run with ``ARGUMENTS`` writes (2 variations, one evaluation set of one block)."""
    doc = build_results(task="reach_block", demos=2, seed=0, outcomes={"a": [True, False], "b": [False, False]},
                        encoders={a: {"name": "mae_vit_tiny", "weights": "random init"} for a in "ab"},
                        extra={"split": "test", "camera": "wrist", "image_size": 64,
                               "config": {"encoders": ["a", "b"], "bc": {"epochs": 3, "seed": 0},
                                          "controller": {"hidden": [256, 128, 64], "proj_dim": 128}},
                               "config_hash": run_hash(ARGUMENTS), "arguments": hashed_arguments(ARGUMENTS)})
    for e in doc["encoders"].values():
        e["steps"] = [12, 40]
    doc["eval_sets"] = {"wood": {"env": [{"objects": "wood_cube"}],
                                 "encoders": {a: {"success_rate": 0.5, "successes": [True, False]} for a in "ab"}}}
    return doc


def _set(doc: dict, path: str, value) -> dict:
    *parents, last = path.split("/")
    node = doc
    for key in parents:
        node = node[key]
    node[last] = value
    return doc


@pytest.mark.parametrize("path, value, field, alias, problem", [
    ("encoders/a/successes", "no", "successes", "a", "must be a list of 2 booleans (one per trial), got 'no'"),
    ("encoders/a/successes", "yes", "successes", "a", "must be a list of 2 booleans (one per trial), got 'yes'"),
    ("encoders/b/successes", [False], "successes", "b", "must be a list of 2 booleans (one per trial), got a list of 1"),
    ("encoders/a/successes", [1, 0], "successes", "a", "must be a list of 2 booleans (one per trial), got [1, 0]"),
    ("encoders/a/success_rate", 1.0, "success_rate", "a", "is 1.0 but the successes' mean is 0.5"),
    ("encoders/b/steps", [12], "steps", "b", "must be a list of 2 step counts (one per variation), got [12]"),
    ("variations", "2", "variations", None, "must be a positive integer, got '2'"),
    ("config_hash", "0123456789abcdef", "config_hash", None,
     f"is '0123456789abcdef' but the recorded arguments hash to '{run_hash(ARGUMENTS)}'"),
    ("config/bc/epochs", 400, "config.bc", None, "disagrees with the run's arguments (config_hash) on ['epochs']"),
    ("seed", 1, "seed", None, "is 1 but the run's arguments (config_hash) have 0"),
    ("eval_sets/wood/encoders/b/successes", [True], "eval_sets.wood.successes", "b",
     "must be a list of 2 booleans (one per trial), got a list of 1"),
])
def test_a_damaged_results_json_is_one_error_line_naming_file_encoder_and_field(tmp_path, capsys, path, value, field,
                                                                                alias, problem):
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(_set(_results(), path, value)))
    with pytest.raises(SystemExit) as exit_info:
        report_recipe.main([str(run)])
    where = f"encoder {alias!r}, field {field!r}" if alias else f"field {field!r}"
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == (f"error: {run / 'results.json'}: {where}: {problem}; the file was edited or "
                                       "damaged: restore it, or remove it and rerun the run that wrote it\n")
    assert not (run / "report.md").exists()


def test_the_intact_results_json_reports_and_a_subprocess_shows_no_traceback(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(_results()))
    assert read_results(run / "results.json") == _results()
    report_recipe.main([str(run)])
    assert "| default | 2 | a | 50.0% (1/2) |" in (run / "report.md").read_text()
    capsys.readouterr()
    (run / "results.json").write_text(json.dumps(_set(_results(), "encoders/a/successes", "no")))  # was 100 % (2/2)
    out = subprocess.run([sys.executable, "-m", "recipes.report", str(run)], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, env={**os.environ, "MUJOCO_GL": "egl"})
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert out.stderr.strip().splitlines() == [f"error: {run / 'results.json'}: encoder 'a', field 'successes': must "
                                               "be a list of 2 booleans (one per trial), got 'no'; the file was edited "
                                               "or damaged: restore it, or remove it and rerun the run that wrote it"]


def test_offline_results_are_checked_for_what_they_hold(tmp_path):
    """An offline run (recipes.compare dataset=) has action errors per held-out episode, no successes."""
    doc = {"task": "fake_reach", "evaluation": "offline: action error on held-out episodes", "demos": 6, "seed": 0,
           "split": {"heldout_episodes": [3, 5]},
           "encoders": {"a": {"per_episode_nmse": [0.5, 1.5], "action_nmse": 1.0,
                              "per_episode_mse": [0.1, 0.3], "action_mse": 0.2}}}
    path = tmp_path / "results.json"
    path.write_text(json.dumps(doc))
    assert read_results(path) == doc
    with pytest.raises(UserError, match="is an offline comparison"):  # checked, then refused by the pooling
        load_results(path)
    doc["encoders"]["a"]["action_nmse"] = 0.3
    path.write_text(json.dumps(doc))
    with pytest.raises(UserError, match=r"encoder 'a', field 'action_nmse': is 0.3 but the mean of per_episode_nmse "
                                        r"is 1.0"):
        read_results(path)
    doc["encoders"]["a"].update(action_nmse=1.0, per_episode_mse=[0.1])
    path.write_text(json.dumps(doc))
    with pytest.raises(UserError, match=r"field 'per_episode_mse': must be a list of 2 numbers"):
        read_results(path)


def _unwritable_dirs(tmp_path):
    """Output folders this process cannot write: a read-only folder (root writes one anyway) and /sys."""
    out = []
    if os.geteuid() != 0:
        ro = tmp_path / "read_only"
        ro.mkdir()
        ro.chmod(0o555)
        out.append(ro)
    if Path("/sys/kernel").is_dir():
        out.append(Path("/sys/kernel/mvp_tr_report"))  # sysfs refuses new entries, even root's
    return out


def test_an_output_folder_it_cannot_write_is_one_error_line(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(_results()))
    dirs = _unwritable_dirs(tmp_path)
    if not dirs:
        pytest.skip("no folder here that this process cannot write")
    for out in dirs:
        with pytest.raises(SystemExit) as exit_info:
            report_recipe.main([str(run), "--out", str(out)])
        err = capsys.readouterr().err.splitlines()
        assert exit_info.value.code == 2 and len(err) == 1, err
        assert err[0].startswith(f"error: cannot write {out}") and err[0].endswith(
            "; pass --out <folder> (one you can write)"), err
