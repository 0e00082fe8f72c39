"""tasks.make_vector_env: gymnasium AsyncVectorEnv workers behind TaskEnv's torchrl keys (spawned, ~10 s a test)."""

from __future__ import annotations

import os
import signal
import time

import pytest
import torch
from tensordict import TensorDict
from torchrl._utils import seed_generator
from torchrl.envs.utils import check_env_specs

import tasks
from mvp_tr.core import keys
from tasks.vector import TaskVectorEnv
from tests.test_parallel import _actions

KW = dict(image_size=32, max_steps=50)


@pytest.fixture(scope="module")
def venv():
    env = tasks.make_vector_env("reach_block", 2, seed=3, **KW)
    yield env
    env.close(raise_if_closed=False)


def test_vector_env_has_task_env_specs_and_each_worker_is_a_seeded_task_env(venv):
    assert isinstance(venv, TaskVectorEnv) and venv.batch_size == (2,)
    single = [tasks.make_env("reach_block", seed=3, **KW), tasks.make_env("reach_block", seed=seed_generator(3), **KW)]
    try:
        check_env_specs(venv, seed=3)
        # the same keys, dtypes and per-worker shapes as TaskEnv
        for spec_name in ("observation_spec", "action_spec", "reward_spec", "full_done_spec"):
            ours, ref = getattr(venv, spec_name), getattr(single[0], spec_name)
            assert ours == ref.expand(2, *ref.shape), spec_name
        # worker i is TaskEnv seeded like ParallelEnv's worker i: same resets, same steps, same pixels
        assert venv.set_seed(3) == seed_generator(seed_generator(3))
        td, tds = venv.reset(), [e.reset() for e in single]
        for a in _actions(2, 4):
            td["action"] = a
            td = venv.step(td)["next"]
            for i, e in enumerate(single):
                tds[i]["action"] = a[i]
                tds[i] = e.step(tds[i])["next"]
        assert set(td.keys(True, True)) == set(tds[0].keys(True, True))
        for i in range(2):
            for key in tds[i].keys(True, True):
                torch.testing.assert_close(td[key][i], tds[i][key], rtol=0, atol=0, msg=str(key))
        assert not torch.equal(td[keys.STATE][0], td[keys.STATE][1])  # different seeds, different resets
    finally:
        for e in single:
            e.close()


def _step_and_maybe_reset(env, td, steps, seed=0):
    """``steps`` steps through torchrl's step_and_maybe_reset; returns the done flags ``[steps, N]``."""
    dones = []
    for a in _actions(env.batch_size[0], steps, seed=seed):
        td["action"] = a
        out, td = env.step_and_maybe_reset(td)
        dones.append(out["next", "done"].squeeze(-1).clone())
    return torch.stack(dones), td


def test_vector_env_partial_reset_resets_only_the_masked_worker(venv):
    td = venv.reset()
    for a in _actions(2, 3, seed=1):
        td["action"] = a
        td = venv.step(td)["next"]
    before = td[keys.STATE].clone()
    # the env's own reset output: worker 0's current observation, worker 1 freshly reset
    out = venv._reset(TensorDict({"_reset": torch.tensor([[False], [True]])}, batch_size=[2]))
    torch.testing.assert_close(out[keys.STATE][0], before[0], rtol=0, atol=0)
    assert not torch.equal(out[keys.STATE][1], before[1])
    # an all-False mask resets nothing
    same = venv._reset(TensorDict({"_reset": torch.zeros(2, 1, dtype=torch.bool)}, batch_size=[2]))
    torch.testing.assert_close(same[keys.STATE], out[keys.STATE], rtol=0, atol=0)


def test_vector_env_workers_out_of_step_reset_on_their_own_episode_ends():
    env = tasks.make_vector_env("reach_block", 2, seed=0, image_size=32, max_steps=3)
    try:
        td = env.reset()
        td["action"] = torch.zeros(2, 8)
        td = env.step(td)["next"]  # both at step 1
        td.set("_reset", torch.tensor([[False], [True]]))
        td = env.reset(td)  # worker 1 back to step 0: the two episodes are now one step apart
        dones, _ = _step_and_maybe_reset(env, td, 7)
        # worker 0 ends after 2 more steps, then every 3; worker 1 one step later. Resetting all
        # workers on any done (or none) would put both on the same beat.
        assert dones[:, 0].nonzero().flatten().tolist() == [1, 4]
        assert dones[:, 1].nonzero().flatten().tolist() == [2, 5]
    finally:
        env.close()


def test_vector_env_partial_steps_are_refused_not_silently_run(venv):
    td = venv.reset()
    td["action"] = torch.zeros(2, 8)
    td["_step"] = torch.tensor([[True], [False]])
    with pytest.raises(NotImplementedError, match="partial steps"):
        venv.step(td)


def test_vector_env_variation_is_broadcast_and_matches_task_env(venv):
    single = tasks.make_env("reach_block", **KW)
    try:
        with pytest.raises(ValueError, match="out of range"):  # checked in the parent: no worker dies
            venv.set_variation(16)
        assert venv.reset().device == torch.device("cpu")
        venv.set_variation(5)
        single.set_variation(5)
        td, ref = venv.reset(), single.reset()
        assert td["variation"].tolist() == [[5], [5]]
        for i in range(2):  # the same k gives the same first image, whichever worker
            assert torch.equal(td[keys.image_key()][i], ref[keys.image_key()])
        venv.set_variation(None)
        assert venv.reset()["variation"].tolist() == [[keys.RANDOM_VARIATION]] * 2
    finally:
        single.close()


def test_vector_env_counts_safety_interventions_per_worker(venv):
    td = venv.reset()
    before = venv.safety_counts()
    td["action"] = torch.tensor([[float("nan")] * 8, [0.0] * 8])  # the NaN action is held, not simulated
    td = venv.step(td)["next"]
    after = venv.safety_counts()
    assert after[0]["nonfinite"] == before[0]["nonfinite"] + 1 and after[1]["nonfinite"] == before[1]["nonfinite"]
    assert td["safety_violation"].squeeze(-1).tolist() == [True, False]
    assert torch.isfinite(td[keys.STATE]).all()
    # a partial reset of worker 1 leaves worker 0's episode flag as it was
    out = venv._reset(TensorDict({"_reset": torch.tensor([[False], [True]])}, batch_size=[2]))
    assert out["safety_violation"].squeeze(-1).tolist() == [True, False]
    assert not venv.reset()["safety_violation"].any()


@pytest.mark.timeout(60)
def test_vector_env_reports_a_killed_worker_instead_of_hanging_and_still_closes():
    env = tasks.make_vector_env("reach_block", 2, seed=0, image_size=32)
    procs = list(env._venv.processes)
    td = env.reset()
    os.kill(procs[1].pid, signal.SIGKILL)
    procs[1].join(5)
    t0 = time.monotonic()
    with pytest.raises((EOFError, BrokenPipeError, ConnectionError, RuntimeError)):
        env.step(env.rand_action(td))
    assert time.monotonic() - t0 < 10
    env.close()  # does not raise, and the surviving worker is stopped too
    assert not any(p.is_alive() for p in procs)


@pytest.mark.timeout(60)
def test_vector_env_times_out_on_a_hung_worker():
    env = tasks.make_vector_env("reach_block", 1, seed=0, image_size=32, timeout=2.0)
    procs = list(env._venv.processes)
    try:
        td = env.reset()
        os.kill(procs[0].pid, signal.SIGSTOP)  # alive, but never answers
        t0 = time.monotonic()
        with pytest.raises(Exception, match="timed out"):
            env.step(env.rand_action(td))
        assert time.monotonic() - t0 < 10
    finally:
        os.kill(procs[0].pid, signal.SIGCONT)
        env.close()
    assert not any(p.is_alive() for p in procs)


def _cpu_seconds(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="reads worker CPU time from /proc (Linux)")
def test_vector_env_spinning_wait_is_bounded_and_changes_no_result(venv):
    assert venv.spin_s > 0  # the default: workers poll a moment for the next command, then block
    blocking = tasks.make_vector_env("reach_block", 2, seed=3, spin_s=0.0, **KW)
    try:
        venv.set_seed(3)
        acts = _actions(2, 3, seed=2)
        states = []
        for env in (venv, blocking):
            td = env.reset()
            for a in acts:
                td["action"] = a
                td = env.step(td)["next"]
            states.append(td[keys.STATE])
        torch.testing.assert_close(states[0], states[1], rtol=0, atol=0)
        # an idle spinning worker stops spinning after spin_s: ~no CPU over half a second
        pids = [p.pid for p in venv._venv.processes]
        before = [_cpu_seconds(p) for p in pids]
        time.sleep(0.5)
        used = [_cpu_seconds(p) - b for p, b in zip(pids, before)]
        assert max(used) < 0.1, used
    finally:
        blocking.close()


def test_make_vector_env_rejects_an_unknown_task_and_zero_workers():
    with pytest.raises(ValueError, match="unknown task"):
        tasks.make_vector_env("no_such_task", 2)
    with pytest.raises(ValueError, match="num_workers"):
        TaskVectorEnv("reach_block", 0)
    with pytest.raises(ValueError, match="spin_s"):
        TaskVectorEnv("reach_block", 1, spin_s=-1.0)
