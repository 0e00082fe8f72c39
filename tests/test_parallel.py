"""tasks.make_parallel_env: torchrl ParallelEnv with a sleeping parent (spawned workers, ~10-20 s each test)."""

from __future__ import annotations

import functools
import os
import signal
import time

import pytest
import torch
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

import tasks
from mvp_tr.core import keys
from tasks.parallel import TaskParallelEnv


def _actions(n, steps, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(steps, n, 8, generator=g) - 0.5) * 0.1  # within the 0.1 rad cap


def _run(env, actions):
    td = env.reset()
    states = [td[keys.STATE].clone()]
    for a in actions:
        td["action"] = a
        td = env.step(td)["next"]
        states.append(td[keys.STATE].clone())
    return torch.stack(states), td


def test_parallel_env_matches_stock_parallel_env_and_passes_specs():
    kw = dict(image_size=32, max_steps=50)
    ours = tasks.make_parallel_env("reach_block", 2, seed=3, **kw)
    stock = ParallelEnv(2, functools.partial(tasks.make_env, "reach_block", **kw))
    try:
        assert isinstance(ours, TaskParallelEnv) and ours.batch_size == (2,)
        check_env_specs(ours, seed=3)
        stock.set_seed(3)
        ours.set_seed(3)
        acts = _actions(2, 6)
        s_ours, td = _run(ours, acts)
        s_stock, _ = _run(stock, acts)
        torch.testing.assert_close(s_ours, s_stock, rtol=0, atol=0)  # same workers, same seeds, same steps
        assert not torch.equal(s_ours[0, 0], s_ours[0, 1])  # seed 3 and its seed_generator successor: different resets
        assert td[keys.image_key("wrist")].shape == (2, 3, 32, 32)
        assert ours.rollout(4).shape == (2, 4)
    finally:
        ours.close()
        stock.close()


def test_parallel_env_parent_sleeps_while_waiting(monkeypatch):
    env = tasks.make_parallel_env("reach_block", 1, seed=0, image_size=32)
    try:
        td = env.reset()
        env.step(env.rand_action(td))
        # the worker idles; a wait that cannot finish must not burn the parent's core
        flags, idx = env._shm_done_flags, env._worker_indices
        assert not flags[idx[0]]
        monkeypatch.setattr(env, "BATCHED_PIPE_TIMEOUT", 0.5)
        c0, t0 = time.process_time(), time.monotonic()
        with pytest.raises(RuntimeError, match="time limit"):
            env._wait_for_workers(range(1))
        cpu, wall = time.process_time() - c0, time.monotonic() - t0
        assert wall >= 0.5 and cpu < 0.5 * wall, (cpu, wall)
    finally:
        monkeypatch.undo()
        env.close(raise_if_closed=False)


def test_parallel_env_reports_a_killed_worker_instead_of_hanging():
    env = tasks.make_parallel_env("reach_block", 2, seed=0, image_size=32)
    try:
        td = env.reset()
        os.kill(env._workers[1].pid, signal.SIGKILL)
        env._workers[1].join(5)
        t0 = time.monotonic()
        with pytest.raises((RuntimeError, BrokenPipeError, EOFError, ConnectionError)):
            env.step(env.rand_action(td))
        assert time.monotonic() - t0 < 10
    finally:
        try:
            env.close(raise_if_closed=False)
        except Exception:  # noqa: BLE001 - the pool is already torn down after a dead worker
            pass


def test_parallel_env_names_a_dead_worker_when_the_shutdown_races(monkeypatch):
    import torchrl.envs.batched_envs as batched

    env = tasks.make_parallel_env("reach_block", 2, seed=0, image_size=32)
    try:
        td = env.reset()
        live, dead = env._workers
        os.kill(dead.pid, signal.SIGKILL)
        dead.join(5)

        def racing_check(processes):  # torchrl's dead-worker check when a live worker is slow to exit
            os.kill(live.pid, signal.SIGSTOP)
            live.terminate()
            live.close()  # ValueError: still running

        monkeypatch.setattr(batched, "_check_for_faulty_process", racing_check)
        with pytest.raises(RuntimeError, match="a ParallelEnv worker died"):
            env.step(env.rand_action(td))
        assert not live.is_alive() and live.exitcode in (-signal.SIGTERM, -signal.SIGKILL)
    finally:
        try:
            env.close(raise_if_closed=False)
        except Exception:  # noqa: BLE001 - the pool is already torn down after a dead worker
            pass


def test_make_parallel_env_rejects_an_unknown_task():
    with pytest.raises(ValueError, match="unknown task"):
        tasks.make_parallel_env("no_such_task", 2)
