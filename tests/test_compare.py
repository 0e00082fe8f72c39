"""recipes.compare end to end on a tiny config, and one clear error for each bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mvp_tr.pipeline import resolve_encoders, run_compare

ROOT = Path(__file__).resolve().parents[1]


def _compare(*overrides, cwd):
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    return subprocess.run([sys.executable, "-m", "recipes.compare", *overrides], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("compare")
    run_dir = tmp / "run"
    out = _compare("task=reach_block", "encoders=[mae_vit_tiny:random,scratch]", "demos=2", "variations=3",
                   "seed=1", "bc.epochs=150", "bc.warmup_epochs=10", "bc_end_to_end.epochs=1", "progress=false",
                   f"data_root={tmp / 'data'}", f"hydra.run.dir={run_dir}", cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    return run_dir, out


def test_compare_writes_results_report_and_plot(tiny_run):
    run_dir, out = tiny_run
    assert out.stdout.strip().splitlines()[-1] == str(run_dir)
    res = json.loads((run_dir / "results.json").read_text())
    assert res["task"] == "reach_block" and res["demos"] == 2 and res["variations"] == 3 and res["seed"] == 1
    assert set(res["encoders"]) == {"mae_vit_tiny:random", "scratch"}
    for alias, e in res["encoders"].items():
        assert len(e["successes"]) == 3 and all(isinstance(s, bool) for s in e["successes"])
        assert e["success_rate"] == pytest.approx(sum(e["successes"]) / 3)
        lo, hi = e["ci95"]
        assert 0 <= lo <= e["success_rate"] <= hi <= 1
        assert (run_dir / "policies" / alias / "policy.pt").exists()
    mae = res["encoders"]["mae_vit_tiny:random"]
    assert mae["bc_final_loss"] < mae["bc_first_loss"] / 10  # BC on real ReachBlock expert demos
    assert mae["name"] == "mae_vit_tiny" and "random" in mae["weights"] and "pretrained" not in mae["weights"]
    assert "random" in res["encoders"]["scratch"]["weights"]
    assert "| mae_vit_tiny:random |" in (run_dir / "report.md").read_text()
    assert (run_dir / "success.png").read_bytes()[:4] == b"\x89PNG"


def test_compare_reuses_demos_and_feature_cache(tiny_run, tmp_path):
    run_dir, _ = tiny_run
    data = run_dir.parent / "data"
    before = {p: p.stat().st_mtime_ns for p in data.rglob("*") if p.is_file()}
    run2 = tmp_path / "run2"
    out = _compare("task=reach_block", "encoders=[mae_vit_tiny:random]", "demos=2", "variations=1", "seed=1",
                   "bc.epochs=2", "progress=false", f"data_root={data}", f"hydra.run.dir={run2}", cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    after = {p: p.stat().st_mtime_ns for p in data.rglob("*") if p.is_file() and p in before}
    changed = [str(p) for p in before if after.get(p) != before[p] and not p.name.endswith(".lock")]
    assert not changed, changed  # demos and cached features were reused, not rewritten


def test_cli_error_is_one_line(tmp_path):
    out = _compare("task=reach_blok", f"data_root={tmp_path}", f"hydra.run.dir={tmp_path / 'run'}", cwd=ROOT)
    assert out.returncode == 2, (out.stdout[-2000:], out.stderr[-2000:])
    err = out.stderr.strip().splitlines()
    assert err == [err[-1]] and err[-1].startswith("error: unknown task 'reach_blok'"), err[-5:]


@pytest.mark.parametrize("change, message", [
    ({"task": "reach_blok"}, "unknown task 'reach_blok'"),
    ({"encoders": ["mae_vit_tinny"]}, "unknown encoder 'mae_vit_tinny'"),
    ({"demos": 0}, "demos must be a positive integer"),
    ({"variations": 17}, r"variations must be an integer in \[1, 16\]"),
    ({"camera": "head"}, "unknown camera 'head'"),
])
def test_bad_input_gets_one_clear_error_before_any_work(change, message, tmp_path):
    args = dict(task="reach_block", encoders=["mae_vit_tiny:random"], demos=1, variations=1, seed=0,
                camera="wrist", image_size=64, run_dir=tmp_path / "run", data_root=str(tmp_path), progress=False)
    with pytest.raises(ValueError, match=message):
        run_compare(**{**args, **change})
    assert not any(tmp_path.rglob("episode_*")) and not any(tmp_path.rglob("*.pt"))


def test_encoders_must_be_a_list():
    with pytest.raises(ValueError, match="must be a list"):
        resolve_encoders("m")  # what an unquoted, shell-globbed 'encoders=[...]' turns into
    assert [c.weights for c in resolve_encoders(["scratch_resnet18", "mae_vit_small", "mae_vit_tiny:/x.pth"])] \
        == ["random", "published", "/x.pth"]
    with pytest.raises(ValueError, match="twice"):
        resolve_encoders(["mae", "mae"])


def test_controller_init_depends_on_the_seed_not_on_the_process_history(tiny_run, tmp_path):
    """Two contenders trained after different amounts of unrelated random draws are the same policy."""
    import torch

    from mvp_tr.pipeline import prepare_demos, train_contender

    data = tiny_run[0].parent / "data"
    dataset = prepare_demos("reach_block", 2, camera="wrist", image_size=224, seed=1, data_root=str(data),
                            progress=False)
    (choice,) = resolve_encoders(["mae_vit_tiny:random"])
    states = []
    for i, history in enumerate((0, 1)):
        torch.manual_seed(123 + history)  # what ran before differs (another contender, a file read ...)
        contender, _ = train_contender(choice, dataset, camera="wrist", controller={"hidden": [32]},
                                       bc={"epochs": 1, "seed": 1}, bc_end_to_end={}, out_dir=tmp_path / str(i),
                                       cache_root=str(data / "features"), progress=False)
        states.append({k: v.clone() for k, v in contender.policy.state_dict().items()})
    assert states[0].keys() == states[1].keys()
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
