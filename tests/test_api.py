"""The public surface: ``from mvp_tr import ...`` (resolved on first use, ``import mvp_tr`` stays light), the
gymnasium ids that ``import mvp_tr`` registers, and the console scripts of ``[project.scripts]``."""

from __future__ import annotations

import importlib
import inspect
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import mvp_tr
from tests import ROOT

API = {"create_encoder": "encoders", "EncoderTransform": "encoders", "make_env": "tasks", "compare": "mvp_tr.study.compare",
       "train_bc": "mvp_tr.bc.train", "evaluate": "mvp_tr.evaluate", "report": "mvp_tr.reports.study"}
HEAVY = ("torch", "torchrl", "tensordict", "mujoco", "timm", "tasks", "encoders")
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def _python(code: str, *, cwd=ROOT, timeout=300) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def _last_json(out: subprocess.CompletedProcess):
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


# ---- the Python API -------------------------------------------------------------------------------------
def test_every_api_name_is_the_function_of_its_module():
    assert set(API) <= set(mvp_tr.__all__) and set(API) <= set(dir(mvp_tr))
    for name, module in API.items():
        assert getattr(mvp_tr, name) is getattr(importlib.import_module(module), name), name
        assert ">>>" in inspect.getdoc(getattr(mvp_tr, name)), f"{name} has no docstring example"
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mvp_tr.nope  # noqa: B018


def test_import_mvp_tr_imports_nothing_heavy_and_each_name_on_first_use():
    code = (f"import json, sys, mvp_tr\nbefore = [m for m in {HEAVY!r} + ('mvp_tr.study.compare',) if m in sys.modules]\n"
            "from mvp_tr import report\n"
            "print(json.dumps({'before': before, 'report': 'mvp_tr.reports.study' in sys.modules,"
            " 'pipeline': 'mvp_tr.study.compare' in sys.modules}))")
    assert _last_json(_python(code)) == {"before": [], "report": True, "pipeline": False}


def test_evaluate_and_report_are_the_functions_whatever_was_imported_first():
    """``mvp_tr/evaluate.py`` is a module too: importing it must not rebind the name; the reports package is
    ``mvp_tr.reports``, so it never meets the function ``report``."""
    code = ("import json, types\nimport mvp_tr.evaluate, mvp_tr.reports.run\nfrom mvp_tr.evaluate import Trial\n"
            "import mvp_tr\nfrom mvp_tr import evaluate, report\nimport importlib\n"
            "print(json.dumps([type(x).__name__ for x in (evaluate, report, mvp_tr.evaluate, mvp_tr.reports.run,"
            " importlib.import_module('mvp_tr.evaluate'))] + [report.__module__]))")
    assert _last_json(_python(code)) == ["function"] * 3 + ["module", "module", "mvp_tr.reports.study"]


def test_compare_defaults_are_the_recipe_config():
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(ROOT / "recipes" / "conf" / "compare.yaml")
    params = inspect.signature(mvp_tr.compare).parameters
    for name in ("demos", "seed", "variations", "camera", "image_size"):
        assert params[name].default == cfg[name], name


# ---- gymnasium ------------------------------------------------------------------------------------------
def test_import_mvp_tr_alone_registers_the_gymnasium_ids_and_reach_block_passes_check_env():
    code = ("import json, sys\nimport mvp_tr, gymnasium\nfrom gymnasium.utils.env_checker import check_env\n"
            "from mvp_tr.core.gym_ids import BUILTIN_TASKS, default_gym_id\n"
            "steps = {n: gymnasium.spec(default_gym_id(n)).max_episode_steps for n in BUILTIN_TASKS}\n"
            "tasks_before = 'tasks' in sys.modules\n"
            "env = gymnasium.make('mvp_tr/ReachBlock-v0', image_size=32)\n"
            "check_env(env.unwrapped, skip_render_check=True)\n"
            "env.reset(seed=0)\nn = 0\ntruncated = terminated = False\n"
            "while not (truncated or terminated):\n"
            "    _, _, terminated, truncated, _ = env.step(env.action_space.sample() * 0)\n    n += 1\n"
            "import tasks\n"
            "print(json.dumps({'tasks_before': tasks_before, 'steps': steps, 'limit': env.spec.max_episode_steps,"
            " 'ran': n, 'truncated': truncated, 'own': {t: tasks.task_class(t).default_max_steps for t in BUILTIN_TASKS},"
            " 'listed': sorted(tasks.list_tasks())}))")
    r = _last_json(_python(code))
    assert r["tasks_before"] is False  # registering imported no task
    assert r["steps"] == r["own"] and r["steps"]["reach_block"] == 50 and r["steps"]["pick_sink"] == 60
    assert r["listed"] == sorted(r["steps"])
    assert r["limit"] == 50 and r["ran"] == 50 and r["truncated"]


def test_a_registered_id_with_another_step_limit_is_refused():
    from mvp_tr.core.gym_ids import register_gym_id

    assert register_gym_id("reach_block", max_episode_steps=50) == "mvp_tr/ReachBlock-v0"  # the same: a no-op
    with pytest.raises(ValueError, match=r"'mvp_tr/ReachBlock-v0' is registered .*BUILTIN_TASKS"):
        register_gym_id("reach_block", max_episode_steps=7)


# ---- console scripts ------------------------------------------------------------------------------------
def test_every_script_names_a_command_line_function():
    assert set(SCRIPTS) == {f"mvp-{r}" for r in ("compare", "scale", "report", "pretrain", "deploy", "record", "convert")}
    assert all(target.partition(":")[0] == f"recipes.{script[len('mvp-'):]}" for script, target in SCRIPTS.items())
    # in a child: importing the recipes registers Hydra schemas that would leak into other tests
    code = (f"import importlib, json\ntargets = {sorted(SCRIPTS.values())!r}\n"
            "print(json.dumps([callable(getattr(importlib.import_module(t.split(':')[0]), t.split(':')[1]))"
            " for t in targets]))")
    assert _last_json(_python(code)) == [True] * len(SCRIPTS)


def _script(name: str) -> Path:
    path = Path(sys.executable).with_name(name)
    if not path.exists():
        pytest.skip(f"{name} is not installed: pip install -e . --no-deps")
    return path


def _run(argv, cwd) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    return subprocess.run([str(a) for a in argv], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("name, first", [("mvp-compare", "Compare encoders on one task under the paper's protocol."),
                                         ("mvp-report", "usage: mvp-report")])
def test_scripts_run_from_any_folder(name, first, tmp_path):
    out = _run([_script(name), "--help"], tmp_path)
    assert out.returncode == 0 and out.stdout.startswith(first), out.stderr[-2000:]


def test_the_config_is_found_from_another_folder(tmp_path):
    out = _run([_script("mvp-compare"), "--cfg", "job"], tmp_path)
    assert out.returncode == 0 and out.stdout.startswith("task: reach_block"), out.stderr[-2000:]
    assert not (tmp_path / "outputs").exists()


def test_a_bad_override_is_the_same_error_line_and_exit_2_as_python_m(tmp_path):
    script = _run([_script("mvp-compare"), "+demo=2"], tmp_path)
    module = _run([sys.executable, "-m", "recipes.compare", "+demo=2"], ROOT)
    errors = [[ln for ln in o.stderr.splitlines() if ln.startswith("error:")] for o in (script, module)]
    assert script.returncode == module.returncode == 2
    assert errors[0] == errors[1] and len(errors[0]) == 1 and "did you mean demos?" in errors[0][0]
