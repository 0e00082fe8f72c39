"""recipes.deploy and mvp_tr.deploy.policies: a policy deployed dry-run on the fake xArm (steps and guards printed, the
NaN hold, the e-stop key), one clear error per mismatch before any command reaches the fake SDK, and the
operator's evaluation (model by model per variation, voided trials, resume after a crash)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from mvp_tr.bc.saved import save_policy
from mvp_tr.core.errors import UserError
from mvp_tr.config import ControllerConfig
from mvp_tr.policy import make_policy
from tests import ROOT

ENCODER = "mae_vit_tiny_112"  # 192-d, random weights rebuilt from the checkpoint's seed
FAST = {"camera_warmup_s": 0.0, "control_dt": 0.05}  # the fake arm at 20 Hz: trials take a fraction of a second
MOTION = ("set_servo_angle_j", "set_gripper_position", "set_position", "set_servo_angle")


def _policy(path, *, seed=0, state_dim=8, action_dim=8, feature_dim=192, **meta):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        policy = make_policy(ControllerConfig(feature_dim=feature_dim, state_dim=state_dim, action_dim=action_dim,
                                              normalize_features=False))
    meta = {"task": "reach_block", "robot": "xarm7", "camera": "wrist", "image_size": 64, **meta}
    return save_policy(path, policy, encoder=ENCODER, weights_id=f"random-seed{seed}", **meta)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A compare-shaped run dir with two policies (a, b) and its results.json."""
    root = tmp_path_factory.mktemp("compare_run")
    encoders = {}
    for seed, alias in enumerate("ab"):
        _policy(root / "policies" / alias, seed=seed)
        encoders[alias] = {"name": ENCODER, "family": "mae", "weights": f"random init (seed {seed})",
                           "weights_id": f"random-seed{seed}", "weights_file": None, "trainable": False,
                           "success_rate": 0.0, "ci95": [0.0, 1.0], "successes": [False]}
    (root / "results.json").write_text(json.dumps({
        "task": "reach_block", "demos": 2, "variations": 1, "seed": 0, "camera": "wrist", "image_size": 64,
        "split": "test", "encoders": encoders, "config": {"encoders": ["a", "b"], "bc": {"seed": 0}}}))
    return root


@pytest.fixture
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # a loaded 2-core machine: one thread is faster for a tiny ViT
    yield
    torch.set_num_threads(before)


def _fake_api():
    from tasks.real.fakes import FakeXArmAPI

    return FakeXArmAPI()


def _motion(api) -> list:
    return [c for c in api.calls if c.name in MOTION]


def _deploy(*overrides):
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    return subprocess.run([sys.executable, "-m", "recipes.deploy", *overrides], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)


def test_recipe_dry_run_prints_each_step_and_the_run_dir_last(run, tmp_path):
    out = _deploy(f"policy={run}", "alias=b", "robot=xarm7", "dry_run=true", "max_steps=3", "threads=1",
                  "+env.camera_warmup_s=0", f"hydra.run.dir={tmp_path / 'd'}")
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.strip().splitlines()
    assert lines[-1] == str(tmp_path / "d")
    steps = [ln for ln in lines if ln.startswith("step ")]
    assert len(steps) == 3 and all("action [" in s and "sent [" in s and "guards: " in s for s in steps)
    episode = json.loads((tmp_path / "d" / "episode.json").read_text())
    assert episode["steps"] == 3 and episode["dry_run"] and episode["policy"].endswith("policies/b")
    assert len(episode["latency_ms"]) == 3 and episode["periods"]["n"] == 3  # the env's own RateLoop, measured
    assert (tmp_path / "d" / "preview.png").read_bytes()[:4] == b"\x89PNG"


def test_bad_input_is_one_error_line_exit_2_before_the_robot_moves(run, tmp_path, capsys):
    from mvp_tr.deploy.run import run_deploy
    from recipes.cli import user_errors

    api = _fake_api()
    with pytest.raises(SystemExit) as exit_info, user_errors():  # what recipes.deploy.main wraps run_deploy in
        run_deploy(policy=str(run), alias="a", robot="allegro", run_dir=tmp_path / "e", env_options={"api": api})
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == (f"error: policy a ({run / 'policies/a'}) was trained for the xarm7 "
                                       "(task reach_block), not the allegro: deploy it with robot=xarm7, or train a "
                                       "policy on one of the allegro's tasks\n")
    assert _motion(api) == [] and not (tmp_path / "e").exists()


def test_dry_run_commands_reach_the_fake_sdk_and_a_nan_policy_holds(run, one_thread):
    from mvp_tr.deploy.policies import prepare_deployment
    from mvp_tr.deploy.loop import run_episode

    api = _fake_api()
    (policy,), env = prepare_deployment(run, robot="xarm7", aliases=["a"], dry_run=True,  # at 5 Hz: no stall holds
                                        env_options={"api": api, "camera_warmup_s": 0.0})
    try:
        lines = []
        ep = run_episode(env, policy.actor, max_steps=3, echo=lines.append, verbose=True)
        assert ep.steps == 3 and ep.stopped == "step limit" and len(lines) == 3
        assert len(_motion(api)) > 3  # the reset's ramp, then one servo target per step

        class NaNPolicy(torch.nn.Module):  # what a diverged controller emits
            in_keys = policy.actor.in_keys

            def forward(self, td):
                return td.set("action", torch.full((8,), float("nan")))

        n = len(api.calls)
        lines.clear()
        ep = run_episode(env, NaNPolicy(), max_steps=3, echo=lines.append, verbose=True)
        assert all("nan_action" in g for g in ep.guards) and all("guards: nan_action" in ln for ln in lines)
        sent = [c.kwargs["angle"] for c in api.calls[n:] if c.name == "set_servo_angle"]  # the reset's ramp home, then holds
        held = env.core.target[:7].tolist()
        assert len(sent) >= 3 and sent[-3:] == [held] * 3  # each NaN step re-sent the held target
        assert all(x == x for q in sent for x in q)  # never a NaN
    finally:
        env.close()


def test_q_key_stops_through_the_envs_estop_the_moment_it_is_typed(run, one_thread):
    """The key is typed in the middle of a 200 ms step: the listener thread calls ``estop()`` within milliseconds.
    The loop used to poll the key only between two steps, so the e-stop waited for the rest of the step (~150 ms)."""
    import time

    from mvp_tr.deploy.policies import prepare_deployment
    from mvp_tr.deploy.loop import run_episode

    api = _fake_api()
    (policy,), env = prepare_deployment(run, robot="xarm7", aliases=["a"], dry_run=True,
                                        env_options={"api": api, "camera_warmup_s": 0.0})  # 5 Hz
    typed = {}

    def keys():  # the operator types q 50 ms into the second step: it waits at typed["at"] until read
        if env.core.steps >= 1 and "at" not in typed:
            typed["at"] = time.monotonic() + 0.05
        if "at" in typed and time.monotonic() >= typed["at"] and "read" not in typed:
            typed["read"] = time.monotonic()
            return "q"
        return None

    try:
        ep = run_episode(env, policy.actor, max_steps=10, poll_key=keys)
        assert ep.steps == 2 and ep.stopped == "operator (q): e-stop"
        (stop,) = [c.t for c in api.calls if c.name == "emergency_stop"]
        assert stop - typed["at"] < 0.05, f"the e-stop went out {(stop - typed['at']) * 1e3:.0f} ms after the key"
    finally:
        env.close()


def test_evaluation_asks_before_clearing_a_latched_controller_error(run, tmp_path, one_thread):
    """A collision during a trial latches (the next reset would refuse); the operator's prompt names the code it clears,
    and only after Enter is the arm re-enabled. The evaluation used to ask only after an e-stop."""
    from mvp_tr.deploy.policies import find_policies, load_actor
    from mvp_tr.deploy.operator_eval import operator_evaluation
    from tasks.real.xarm import make_xarm_env

    (policy,) = find_policies(run, aliases=["a"])
    load_actor(policy)
    env = make_xarm_env("reach_block", dry_run=True, image_size=64, cameras=("wrist",), **FAST)
    api, calls = env.core.api, []

    class Colliding(torch.nn.Module):  # the arm collides while the policy computes its second step
        in_keys = policy.actor.in_keys

        def forward(self, td):
            calls.append(1)
            if len(calls) == 3:
                api.inject_error(31)
            return td.set("action", torch.zeros(8))

    policy.actor = Colliding()
    prompts = []
    enabled = []

    def ask(prompt):
        prompts.append(prompt)
        if "is latched" in prompt:
            enabled.append(env.core.latched)  # still latched when asked
        return {0: "", 1: "n"}.get(len(prompts) - 1, "")

    try:
        results = operator_evaluation(env, [policy], tmp_path / "eval", ask=ask, robot="xarm7", variations=1,
                                      max_steps=4, echo=lambda s: None)
        latch = [p for p in prompts if "is latched" in p]
        assert len(latch) == 1 and "controller error 31 (collision caused abnormal current) is latched" in latch[0]
        assert "Enter to re-enable, which clears controller error 31" in latch[0]
        assert enabled == ["controller error 31 (collision caused abnormal current)"] and env.core.latched is None
        assert results["trials"][0]["stopped"] == "guard: sdk_error 31"
        env.core.reset()  # cleared by the operator's enable
    finally:
        env.close()


def test_a_controller_error_ends_the_episode_on_its_guard(run, one_thread):
    from mvp_tr.deploy.policies import prepare_deployment
    from mvp_tr.deploy.loop import run_episode

    api = _fake_api()
    (policy,), env = prepare_deployment(run, robot="xarm7", aliases=["a"], dry_run=True, env_options={"api": api, **FAST})
    calls = []

    class Faulting(torch.nn.Module):  # the controller faults while the policy computes its second step
        in_keys = policy.actor.in_keys

        def forward(self, td):
            calls.append(1)
            if len(calls) == 3:  # the warm-up call, step 0, then step 1
                api.inject_error(22)
            return td.set("action", torch.zeros(8))

    try:
        ep = run_episode(env, Faulting(), max_steps=10)
        assert ep.steps == 2 and ep.stopped == "guard: sdk_error 22", (ep.stopped, ep.guards)
        assert "sdk_error 22" in ep.guards[-1]
    finally:
        env.close()


@pytest.mark.parametrize("case", ["robot", "dims", "camera", "image_size"])
def test_mismatch_is_refused_before_any_command(run, tmp_path, case):
    from mvp_tr.deploy.policies import prepare_deployment

    api, kw = _fake_api(), {}
    if case == "robot":  # an Allegro policy on the xArm
        path = _policy(tmp_path / "p", state_dim=16, action_dim=16, task="allegro_reach", robot="allegro")
        want = "was trained for the allegro (task allegro_reach), not the xarm7"
    elif case == "dims":  # nothing recorded but its sizes: caught on the built env's specs
        path = _policy(tmp_path / "p", state_dim=16, action_dim=16, task=None, robot=None)
        want = "has a 16-d state but the xarm7 has 8: it was trained for another robot"
    elif case == "camera":
        path, kw = run / "policies" / "a", {"cameras": ["table"]}
        want = "was trained on the 'wrist' camera; this robot's env has ['table']: set cameras=[wrist]"
    else:  # the env configured at another size than the policy's 64 px
        path, kw = run / "policies" / "a", {"env_options": {"api": api, "image_size": 96, **FAST}}
        want = "was trained on 64 px images, the env gives 96 px: set image_size=64"
    kw.setdefault("env_options", {"api": api, **FAST})
    with pytest.raises(UserError, match=want.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
        prepare_deployment(path, robot="xarm7", dry_run=True, **kw)
    assert _motion(api) == []  # no command reached the SDK


def test_actor_rebuilds_the_encoder_from_its_weights_file_and_refuses_a_missing_one(tmp_path):
    from encoders import create_encoder
    from encoders.mae import checkpoint_meta
    from mvp_tr.core.checkpoint import atomic_save
    from mvp_tr.deploy.policies import find_policies, load_actor

    enc = create_encoder(ENCODER, seed=7, precision="fp32")  # "trained" weights: a file of its own
    weights = atomic_save({"model": enc.backbone.vit.state_dict(), "meta": checkpoint_meta("vit_tiny", img_size=112)},
                          tmp_path / "weights" / "encoder.pth")
    trained = create_encoder(ENCODER, weights=str(weights), precision="fp32")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(3)
        policy = make_policy(ControllerConfig(feature_dim=192, normalize_features=False))
    run = tmp_path / "run"
    save_policy(run / "policies" / "m", policy, encoder=ENCODER, weights_id=trained.weights_id,
                task="reach_block", robot="xarm7", camera="wrist", image_size=64)
    info = {"name": ENCODER, "weights": trained.weights_description, "weights_file": str(weights), "successes": [True]}
    (run / "results.json").write_text(json.dumps({"task": "reach_block", "variations": 1, "encoders": {"m": info}}))
    (spec,) = find_policies(run)
    actor = load_actor(spec)
    image = torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8)  # the env's [H, W, 3]
    from tensordict import TensorDict

    td = TensorDict({("observation", "image", "wrist"): image, ("observation", "state"): torch.zeros(8)}, [])
    # the actor's encoder takes the machine's precision ("auto": bf16 where the CPU has it natively); the
    # reference is the same weights at the same precision
    same = create_encoder(ENCODER, weights=str(weights), precision=actor[0].module.precision)
    with torch.no_grad():
        want = policy(td.clone().set(("observation", "feature", "wrist"), same(image.permute(2, 0, 1))))["action"]
        torch.testing.assert_close(actor(td)["action"], want, rtol=0, atol=1e-6)  # encoder + controller, composed

    weights.unlink()  # the robot PC lacks the file: one clear line naming where it looked
    with pytest.raises(UserError, match=rf"the encoder weights of policy m .* \({ENCODER}, sha256 "
                                        rf"{trained.weights_id[:12]}…\) are not on this machine \(looked at {weights}"):
        load_actor(find_policies(run)[0])


def test_the_actor_rebuilds_the_feature_mode_the_policy_was_trained_on(tmp_path):
    """A policy trained on the grid feature (9 x 192) deploys with it, not with the entry's default CLS token."""
    from tensordict import TensorDict

    from encoders import create_encoder
    from mvp_tr.deploy.policies import _read_spec, load_actor

    _policy(tmp_path / "grid", feature_dim=9 * 192, feature="grid")
    actor = load_actor(_read_spec(tmp_path / "grid", "grid", {}, {}))
    assert actor[0].module.feature == "grid" and actor[0].module.embed_dim == 9 * 192
    image = torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8)  # the env's [H, W, 3]
    td = TensorDict({("observation", "image", "wrist"): image, ("observation", "state"): torch.zeros(8)}, [])
    same = create_encoder(ENCODER, weights="random", seed=0, feature="grid", precision=actor[0].module.precision)
    with torch.no_grad():
        torch.testing.assert_close(actor(td)[("observation", "feature", "wrist")], same(image.permute(2, 0, 1)), rtol=0, atol=0)
    # a policy that did not record its feature mode and does not fit the default: one line, before anything runs
    _policy(tmp_path / "old", feature_dim=9 * 192)
    with pytest.raises(UserError, match=r"its controller reads 1728 feature values, mae_vit_tiny_112's 'cls' feature "
                                        r"has 192; it was trained on another feature mode"):
        load_actor(_read_spec(tmp_path / "old", "old", {}, {}))
    _policy(tmp_path / "unknown", feature="tokens")
    with pytest.raises(UserError, match=r"feature 'tokens', which this install's mae_vit_tiny_112 does not have"):
        load_actor(_read_spec(tmp_path / "unknown", "unknown", {}, {}))


def test_policies_come_from_a_checked_results_json_and_only_its_models(run, tmp_path):
    import shutil

    from mvp_tr.deploy.policies import find_policies

    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    shutil.copytree(run / "policies" / "a", copy / "policies" / "stale")  # not a model of its results.json
    assert [p.alias for p in find_policies(copy)] == ["a", "b"]
    with pytest.raises(UserError, match=rf"^{copy / 'policies' / 'stale'} is not a model of {copy / 'results.json'} "
                                        r"\(it lists \['a', 'b'\]\)"):
        find_policies(copy, aliases=["stale"])
    doc = json.loads((copy / "results.json").read_text())
    doc["encoders"]["b"]["successes"] = "no"
    (copy / "results.json").write_text(json.dumps(doc))
    with pytest.raises(UserError, match=rf"^{copy / 'results.json'}: encoder 'b', field 'successes': must be a list"):
        find_policies(copy, aliases=["a"])


def _script(answers, prompts):
    it = iter(answers)

    def ask(prompt):
        prompts.append(prompt)
        answer = next(it)
        if isinstance(answer, BaseException):
            raise answer
        return answer

    return ask


def test_operator_evaluation_runs_model_by_model_per_variation_and_resumes(run, tmp_path, one_thread):
    from mvp_tr.deploy.policies import find_policies
    from mvp_tr.deploy.operator_eval import operator_evaluation
    from mvp_tr.results.groups import aggregate, load_results
    from tasks.real.xarm import make_xarm_env

    policies = find_policies(run)
    assert [p.alias for p in policies] == ["a", "b"]
    env = make_xarm_env("reach_block", dry_run=True, image_size=64, cameras=("wrist",), **FAST)
    out = tmp_path / "eval"
    try:
        prompts = []
        # variation 0: a succeeds; b's first trial is voided (bumped), its rerun fails; then a crash before variation 1
        ask = _script(["", "y", "", "r", "the cube was bumped", "", "n", RuntimeError("operator PC crashed")], prompts)
        with pytest.raises(RuntimeError, match="crashed"):
            operator_evaluation(env, policies, out, ask=ask, robot="xarm7", variations=2, max_steps=2, echo=lambda s: None)
        saved = json.loads((out / "trials.json").read_text())
        assert [(t["variation"], t["model"], t["success"]) for t in saved["trials"]] == [(0, "a", True), (0, "b", False)]
        assert saved["voided"][0]["reason"] == "the cube was bumped" and not (out / "results.json").exists()
        starts = [p for p in prompts if "Enter to start" in p]
        assert [p.split("]")[0] for p in starts] == ["[variation 0 · a", "[variation 0 · b", "[variation 0 · b",
                                                    "[variation 1 · a"]
        assert "block at x 0.375 m, y -0.075 m" in starts[0]  # the simulated task's placement of variation 0

        prompts, echoed = [], []
        # resumed at variation 1: the operator e-stops a's trial with q (judged a failure), re-enables the arm
        keys = iter(["q"] + [None] * 100)
        results = operator_evaluation(env, policies, out, ask=_script(["", "n", "", "", "y"], prompts), robot="xarm7",
                                      variations=2, max_steps=2, echo=echoed.append, poll_key=lambda: next(keys))
        assert [p.split("]")[0] for p in prompts if "Enter to start" in p] == ["[variation 1 · a", "[variation 1 · b"]
        assert any("resuming" in e and "2 of 4 trials done" in e for e in echoed)
        assert any("the e-stop is latched" in p for p in prompts)
        assert [c.name for c in env.core.api.calls].count("emergency_stop") == 1
        with pytest.raises(UserError, match="records an operator evaluation of other policies or settings"):
            operator_evaluation(env, policies[:1], out, ask=_script([], []), robot="xarm7", variations=2, max_steps=2)
    finally:
        env.close()
    assert results["encoders"]["a"]["successes"] == [True, False] and results["encoders"]["b"]["successes"] == [False, True]
    assert results["encoders"]["a"]["ci95"][0] > 0.0 and results["evaluation"] == "operator" and results["robot"] == "xarm7"
    assert [(t["variation"], t["model"]) for t in results["trials"]] == [(0, "a"), (0, "b"), (1, "a"), (1, "b")]
    assert results["trials"][2]["stopped"] == "operator (q): e-stop" and results["trials"][3]["stopped"] == "step limit"
    report = (out / "report.md").read_text()
    assert "| a | ✓ | · |" in report and "a vs b: p = 1" in report and "the cube was bumped" in report
    (group,) = aggregate(load_results([out]))  # recipes.report reads it like a compare run
    assert group.task == "reach_block" and group.variations == 2 and set(group.outcomes) == {"a", "b"}


def test_terminal_keys_answer_the_stop_key_first_and_nothing_without_a_terminal():
    import io
    import os
    import time

    from mvp_tr.deploy.loop import TerminalKeys

    with TerminalKeys(io.StringIO()) as poll:  # a pipe / test stream: never a key
        assert poll() is None
    master, slave = os.openpty()
    with os.fdopen(slave, "r") as tty, TerminalKeys(tty) as poll:
        os.write(master, b"aqz")
        time.sleep(0.05)
        assert poll() == "q"  # the e-stop key wins over later keys of the same step
        os.write(master, b"xy")
        time.sleep(0.05)
        assert poll() == "y"
        assert poll() is None
    os.close(master)


def test_evaluate_at_the_end_of_input_is_one_error_line_and_keeps_the_trials(run, tmp_path):
    """``mode=evaluate`` with the operator's input closed (a pipe, Ctrl-D) used to end in an EOFError traceback."""
    out = subprocess.run([sys.executable, "-m", "recipes.deploy", f"policy={run}", "robot=xarm7", "mode=evaluate",
                          "dry_run=true", "variations=1", "max_steps=2", "threads=1", "+env.camera_warmup_s=0",
                          f"hydra.run.dir={tmp_path / 'ev'}"], cwd=ROOT, input="\ny\n", capture_output=True, text=True,
                         timeout=300, env={**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"})
    assert out.returncode == 2, out.stderr[-3000:]
    errors = [ln for ln in out.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert "input ended (end of file)" in errors[0] and "1 of 2 trials are kept" in errors[0] and "to resume" in errors[0]
    saved = json.loads((tmp_path / "ev" / "trials.json").read_text())
    assert [(t["model"], t["success"]) for t in saved["trials"]] == [("a", True)]


def test_recipe_runs_an_episode_through_the_real_sdk_against_the_fake_controller(run, tmp_path):
    """``dry_run=false +env.ip=<controller>``: the unmodified SDK drives the fake controller (mode 6 MOVE_JOINT
    targets arrive and the arm moves); ``fake_camera=true`` stands in for the RealSense this machine lacks."""
    pytest.importorskip("xarm.wrapper", reason="the vendor SDK is the [real] extra: pip install -e '.[real]' -c constraints.txt")
    from tests.tasks.real.conftest import start_controller

    ctl = start_controller()
    try:
        out = _deploy(f"policy={run}", "alias=b", "robot=xarm7", "dry_run=false", "max_steps=3", "threads=1",
                      f"+env.ip={ctl.host}", "+env.fake_camera=true", "+env.camera_warmup_s=0", "+env.control_dt=0.05",
                      f"hydra.run.dir={tmp_path / 'd'}")
        assert out.returncode == 0, out.stderr[-3000:]
        episode = json.loads((tmp_path / "d" / "episode.json").read_text())
        assert episode["steps"] == 3 and not episode["dry_run"]
        moves = [c for c in ctl.servo_log if c.register == 23]  # MOVE_JOINT: mode 6 targets, through the SDK
        assert moves and ctl.mode == 6 and not ctl.unknown
        assert ctl.peak_joint_acc <= 2.5 + 1e-6  # the env's joint_acc cap, on the controller's side
    finally:
        ctl.close()
