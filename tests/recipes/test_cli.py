"""The recipes' command line: every override means something (unknown keys, ``+key`` included, are one error
with a did-you-mean, exit 2), the promised one ``error:`` line for bad inputs, and Ctrl-C as one line, exit 130,
resumable."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from mvp_tr.core.errors import UserError
from recipes.cli import CONF_DIR, check_overrides
from tests import ROOT


def _recipe(recipe, *overrides, timeout=300, **kw):
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    return subprocess.run([sys.executable, "-m", f"recipes.{recipe}", *overrides], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout, **kw)


def _one_error(out) -> str:
    errors = [ln for ln in out.stderr.splitlines() if ln.startswith("error:")]
    assert out.returncode == 2, (out.returncode, out.stderr[-3000:])
    assert len(errors) == 1 and "Traceback" not in out.stderr, out.stderr[-3000:]
    return errors[0]


@pytest.mark.parametrize("argv, match", [
    (["demo=2"], r"^demo: recipes.compare has no option 'demo'; did you mean demos\?"),
    (["+demo=2"], r"^\+demo=2: recipes.compare has no option 'demo'; did you mean demos\?.*never reads"),
    (["+controller.hiden=3"], r"no option 'controller.hiden'; did you mean controller.hidden\?"),
    (["bc.epocs=3"], r"no option 'bc.epocs'; did you mean bc.epochs\?"),
    (["-m", "seed=0,1", "demoz=3"], r"no option 'demoz'; did you mean demos\?"),
    (["demos=["], r"no viable alternative"),
])
def test_an_override_the_recipe_would_not_read_is_refused(argv, match):
    """Before: Hydra refused ``demo=2`` (exit 1) and suggested ``+demo=2``, which it then accepted and ignored."""
    with pytest.raises(UserError, match=match):
        check_overrides("compare", argv)


@pytest.mark.parametrize("argv", [
    ["+env.max_delta=0.05"],                                   # a free-form section
    ["+encoder_defs.mae_sim_random.seed=1"],                   # an encoder entry's own option
    ["+eval_sets={wood: {objects: wood_cube}}"],               # a key that is there but null
    ["++controller.hidden=[3]"],                               # forced onto a key that exists
    ["-m", "seed=0,1,2", "demos=2"],                           # a sweep: its first value is checked
    ["hydra.run.dir=/tmp/x", "task=pick_cube"],
    ["-m", "+preset=paper", "task=reach_block"],               # a config group added whole
])
def test_overrides_the_recipe_reads_pass(argv):
    check_overrides("compare", argv)


def test_a_group_option_that_does_not_exist_and_a_wrong_type_are_one_line():
    import recipes.pretrain  # noqa: F401  (registers its structured schema, as running it does)

    with pytest.raises(UserError, match=r"Could not find 'preset/nope'"):
        check_overrides("compare", ["+preset=nope"])

    with pytest.raises(UserError, match=r"Could not find 'data/nope'; Available options in 'data'; ego; folder"):
        check_overrides("pretrain", ["data=nope"], config_dir=CONF_DIR / "pretrain")
    with pytest.raises(UserError, match=r"epochs=abc.*could not be converted to Integer"):
        check_overrides("pretrain", ["epochs=abc"], config_dir=CONF_DIR / "pretrain")


def test_the_command_line_refusal_is_one_error_line_exit_2():
    line = _one_error(_recipe("compare", "+demo=2"))
    assert "did you mean demos?" in line


@pytest.mark.parametrize("overrides, match", [
    (["data=folder", "data.root={tmp}/missing"], "does not exist"),
    (["data=folder", "data.root={tmp}/empty"], "holds no images"),
    (["data=folder", "data.root={tmp}/bad"], "none of 3 sampled files of 3 is a readable image (3 × not an image)"),
    (["epochs=0"], "epochs=0 must be >= 1"),
    (["warmup_epochs=5", "epochs=2"], "warmup_epochs=5.0 is longer than epochs=2"),
])
def test_pretrain_mistakes_are_one_error_line_and_leave_no_run_dir(tmp_path, overrides, match):
    """Before: ValueError tracebacks (exit 1) and an empty run dir, or (warm-up) a run that never reached its lr."""
    (tmp_path / "empty").mkdir()
    (tmp_path / "bad").mkdir()
    for i in range(3):
        (tmp_path / "bad" / f"{i}.jpg").write_bytes(b"not a jpeg")
    run_dir = tmp_path / "run"
    line = _one_error(_recipe("pretrain", *(o.format(tmp=tmp_path) for o in overrides), f"hydra.run.dir={run_dir}"))
    assert match in line
    assert not run_dir.exists()


def test_record_with_a_task_of_another_robot_is_one_error_line(tmp_path):
    line = _one_error(_recipe("record", "task=allegro_reach", "robot=xarm7", "dry_run=true",
                              f"hydra.run.dir={tmp_path / 'r'}"))
    assert "task 'allegro_reach' is for the allegro robot, not the xArm7" in line


def test_a_warm_up_longer_than_the_schedule_is_refused_before_any_work():
    from mvp_tr.config import BCConfig
    from mvp_tr.study.inputs import check_sections

    with pytest.raises(UserError, match=r"bc_end_to_end.*warmup_epochs=4 must be in \[0, epochs=2\]"):
        check_sections(controller={"hidden": [8]}, bc={}, bc_end_to_end={"epochs": 2, "warmup_epochs": 4})
    BCConfig(epochs=2, warmup_epochs=2)  # the whole schedule as warm-up is allowed


def _wait_for(predicate, timeout):
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.2)


@pytest.mark.parametrize("workers", [None, 2], ids=["serial", "simulator_workers"])
def test_ctrl_c_is_one_line_exit_130_and_the_run_resumes(tmp_path, workers):
    """Before: a KeyboardInterrupt traceback (68-80 lines, from the parent and each simulator worker)."""
    data = tmp_path / "data"
    args = ["task=reach_block", "encoders=[scratch_convnet]", "demos=4", "variations=1", "image_size=32",
            "bc_end_to_end.epochs=1", "bc_end_to_end.warmup_epochs=0", "progress=false", f"data_root={data}",
            f"hydra.run.dir={tmp_path / 'run'}"] + ([f"collect_envs={workers}"] if workers else [])
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    p = subprocess.Popen([sys.executable, "-m", "recipes.compare", *args], cwd=ROOT, env=env, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        _wait_for(lambda: any(data.rglob("episode_000000")) or p.poll() is not None, 240)  # mid-collection
        os.killpg(p.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole foreground group
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err[-3000:]
    assert err.strip().splitlines()[-1] == "interrupted; rerun the same command to resume"
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    assert not list(data.rglob(".partial-*"))
    again = _recipe("compare", *args)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.strip().splitlines()[-1] == str(tmp_path / "run")


def test_help_is_the_recipes_usage_its_documented_options_and_its_own_groups():
    """``--help`` used to be Hydra's: no usage, no YAML comments (where the options are documented), and every
    recipe listed pretrain's ``data`` / ``model`` groups, which compare then refuses."""
    out = _recipe("compare", "--help", timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    text = out.stdout
    assert text.startswith("Compare encoders on one task under the paper's protocol.")
    assert "    python -m recipes.compare task=reach_block" in text  # the usage lines
    assert "demos: 80               # the paper collects 80 per task" in text  # an option with its comment
    groups = text[text.index("Config groups"):]
    assert "preset: paper" in groups and "hydra/launcher: local, slurm" in groups
    assert "data:" not in groups and "model:" not in groups  # pre-training's groups are not compare's
    pretrain = _recipe("pretrain", "--help", timeout=120).stdout
    assert "data: ego, folder, hoi, sim" in pretrain and "preset:" not in pretrain
    # the launchers are recipes/conf's (compare and its studies): pre-training's folder has none to offer
    assert "hydra/launcher" not in pretrain
