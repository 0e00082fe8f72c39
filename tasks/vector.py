"""Several simulated tasks in worker processes through gymnasium's ``AsyncVectorEnv``, as a torchrl env.

:class:`TaskVectorEnv` is a torchrl ``EnvBase`` of batch size ``[num_workers]`` with exactly the keys,
dtypes and specs of :class:`tasks.torchrl_env.TaskEnv` stacked along the batch. Its workers are
gymnasium's (``gymnasium.vector.AsyncVectorEnv``: spawned processes, observations written into shared
memory, commands and small results over pipes, a parent that blocks on the pipes instead of polling).
Each worker runs the task's gymnasium env (:class:`tasks.gym_env.TaskGymEnv`, the same simulator core),
so a worker step is the simulator plus a few dict writes, where torchrl's ``ParallelEnv`` worker also
copies and updates TensorDicts on both sides of every step. It is the batched env to use when
throughput matters (``python -m benchmarks.sim_step`` measures both).

Seeding follows ``ParallelEnv.set_seed`` (worker 0 gets the seed, each next one torchrl's
``seed_generator`` of the previous, without a reset), so worker ``i`` gives the same states and
pixels as ``ParallelEnv``'s worker ``i``. Autoreset is off (gymnasium's ``AutoresetMode.DISABLED``):
torchrl drives resets, and a ``"_reset"`` mask maps to gymnasium's ``reset_mask``, so rollouts,
collectors and ``step_and_maybe_reset`` work as with any torchrl env.

Differences from ``ParallelEnv``:

* ``reset(td)`` without a ``"_reset"`` entry resets every worker (``ParallelEnv`` resets only those
  whose done flags are set); ``step_and_maybe_reset`` always passes the mask.
* Partial steps (a ``"_step"`` mask with False entries, as ``rollout(break_when_any_done=False,
  break_when_all_done=True)`` makes) raise ``NotImplementedError``: gymnasium steps every worker.
* ``set_variation`` is checked in the parent and broadcast to every worker (as ``ParallelEnv`` does).
  Any exception inside a worker ends that worker (gymnasium's worker loop), and the env must be
  rebuilt; waits time out after torchrl's ``BATCHED_PIPE_TIMEOUT`` (``timeout`` per instance).
* No per-worker devices.

Example:
    >>> from tasks import make_vector_env
    >>> env = make_vector_env("reach_block", 2, seed=0)      # doctest: +SKIP
    >>> env.rollout(10).batch_size                            # doctest: +SKIP
    torch.Size([2, 10])
"""

from __future__ import annotations

import functools
import os
import time

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict
from torchrl._utils import BATCHED_PIPE_TIMEOUT, seed_generator
from torchrl.envs import EnvBase

from mvp_tr.core.keys import (ACTION, DONE, REWARD, SAFETY_VIOLATION, SUCCESS, TERMINATED, TRUNCATED)
from tasks.base import check_variation
from tasks.torchrl_env import output_td, skip_step_proc_data

__all__ = ["TaskVectorEnv", "make_vector_env", "SPIN_S"]

SPIN_S = 0.001  # default spinning wait of a worker between commands (s)


def _gym_task(name: str, cfg: dict):
    """Runs in a worker: the task's gymnasium env, unwrapped (no checker / order-enforcing wrappers)."""
    from tasks.gym_env import TaskGymEnv

    return TaskGymEnv(name, **cfg)


class _SpinningPipe:
    """A worker's end of its command pipe whose ``recv`` polls for up to ``spin_s`` (yielding the
    CPU between polls) before it blocks; everything else is the pipe's own."""

    def __init__(self, pipe, spin_s: float):
        self._pipe, self._spin_s = pipe, spin_s

    def recv(self):
        pipe = self._pipe
        if not pipe.poll(0):
            end = time.perf_counter() + self._spin_s
            while time.perf_counter() < end and not pipe.poll(0):
                os.sched_yield()
        return pipe.recv()

    def __getattr__(self, name):
        return getattr(self._pipe, name)


def _spinning_worker(index, env_fn, pipe, *rest, spin_s: float):
    """gymnasium's own worker loop, reading its commands through a :class:`_SpinningPipe` (the other
    arguments, which vary across gymnasium 1.x versions, are passed through as they come)."""
    from gymnasium.vector.async_vector_env import _async_worker

    _async_worker(index, env_fn, _SpinningPipe(pipe, spin_s), *rest)


class TaskVectorEnv(EnvBase):
    """``num_workers`` copies of a task stepping in parallel worker processes (see the module docstring).

    Args:
        name: task name from :func:`tasks.list_tasks`.
        num_workers: worker processes (the batch size).
        device: device of the output tensors.
        context: multiprocessing start method of the workers (``"spawn"``: safe with EGL and torch).
        timeout: seconds a reset or step may take before ``multiprocessing.TimeoutError``
            (default: torchrl's ``BATCHED_PIPE_TIMEOUT``, as for ``ParallelEnv``).
        spin_s: after each command a worker polls for the next one this long (yielding the CPU
            between polls) before it blocks. A core that idles between steps runs the next step
            slower on the machines measured here; ``0`` keeps gymnasium's blocking wait.
        **cfg: as for :func:`tasks.make_core` (``cameras``, ``image_size``, ``max_steps``,
            ``render_quality``, ``max_delta``, ...).

    Scripts that build one need an ``if __name__ == "__main__":`` guard (spawned workers).
    """

    batch_locked = True
    _step_proc_data = skip_step_proc_data

    def __init__(self, name: str, num_workers: int = 2, *, device="cpu", context: str = "spawn",
                 timeout: float | None = None, spin_s: float = SPIN_S, **cfg):
        import tasks
        from tasks.torchrl_env import TaskEnv

        num_workers = int(num_workers)
        if num_workers < 1:
            raise ValueError(f"num_workers={num_workers}; need at least 1")
        if spin_s < 0:
            raise ValueError(f"spin_s={spin_s}; need >= 0")
        meta = TaskEnv(tasks.make_core(name, **cfg), device=device)  # specs and attributes, never stepped
        super().__init__(device=device, batch_size=torch.Size([num_workers]))
        self.observation_spec = meta.observation_spec.expand(num_workers).clone()
        self.action_spec = meta.action_spec.expand(num_workers, *meta.action_spec.shape).clone()
        self.reward_spec = meta.reward_spec.expand(num_workers, *meta.reward_spec.shape).clone()
        self.done_spec = meta.full_done_spec.expand(num_workers).clone()
        self.task_name, self.cameras, self.image_size = meta.task_name, meta.cameras, meta.image_size
        self.state_dim, self.action_dim = meta.state_dim, meta.action_dim
        self.max_steps, self.num_variations = meta.max_steps, meta.num_variations
        meta.close()
        self.timeout = BATCHED_PIPE_TIMEOUT if timeout is None else float(timeout)
        self.spin_s = float(spin_s)
        worker = functools.partial(_spinning_worker, spin_s=self.spin_s) if self.spin_s > 0 else None
        self._venv = gymnasium.vector.AsyncVectorEnv(
            [functools.partial(_gym_task, name, dict(cfg)) for _ in range(num_workers)], shared_memory=True,
            copy=False, context=context, autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED, worker=worker)
        # each worker's last success / safety flags: rows a partial reset leaves alone keep theirs
        self._success = torch.zeros(num_workers, 1, dtype=torch.bool)
        self._violation = torch.zeros(num_workers, 1, dtype=torch.bool)

    # ---- attributes forwarded to every worker --------------------------------------------------
    def set_variation(self, k: int | None) -> None:
        """Fix every worker's next resets to evaluation variation ``k`` in [0, 16) (``None``: random).

        Raises:
            ValueError: ``k`` is not an int in [0, 16) or None (checked here, so no worker fails).
        """
        self._venv.call("set_variation", check_variation(k, self.num_variations))

    def safety_counts(self) -> list[dict]:
        """Each worker's safety-layer intervention counts (``SafetyLayer.counts``)."""
        return list(self._venv.get_attr("safety_counts"))

    # ---- EnvBase -------------------------------------------------------------------------------
    def _obs_td(self, obs: dict, **entries) -> TensorDict:
        # The shared-memory arrays are overwritten by the next step: copy each once.
        images = {cam: torch.from_numpy(img.copy()) for cam, img in obs["image"].items()}
        return output_td(self, images, torch.from_numpy(obs["state"].copy()),
                         torch.from_numpy(obs["variation"].copy()),
                         **{SUCCESS: self._success.clone(), SAFETY_VIOLATION: self._violation.clone()}, **entries)

    def _flags(self, infos: dict, key: str) -> torch.Tensor:
        return torch.from_numpy(np.asarray(infos[key], dtype=bool).reshape(-1, 1).copy())

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None:
            mask = mask.reshape(self.batch_size[0], -1).any(-1).cpu().numpy()
        if mask is None or mask.all():
            rows, options = slice(None), None
        else:
            rows, options = torch.from_numpy(mask), {"reset_mask": mask}
        if mask is not None and not mask.any():
            obs = self._venv.observations  # nothing to reset: the current observations
        else:
            self._venv.reset_async(options=options)
            obs, _ = self._venv.reset_wait(timeout=self.timeout)
        self._success[rows] = False
        self._violation[rows] = False
        false = torch.zeros(self.batch_size[0], 1, dtype=torch.bool)
        return self._obs_td(obs, **{DONE: false, TERMINATED: false.clone(), TRUNCATED: false.clone()})

    def _step(self, tensordict: TensorDict) -> TensorDict:
        partial = tensordict.get("_step", None)
        if partial is not None and not bool(partial.all()):
            raise NotImplementedError("TaskVectorEnv steps every worker: partial steps (a '_step' mask) are not "
                                      "supported; use tasks.make_parallel_env, or rollout(..., break_when_any_done=False) "
                                      "without break_when_all_done")
        self._venv.step_async(tensordict.get(ACTION).detach().cpu().numpy())
        obs, reward, terminated, truncated, infos = self._venv.step_wait(timeout=self.timeout)
        self._success, self._violation = self._flags(infos, SUCCESS), self._flags(infos, SAFETY_VIOLATION)
        terminated = torch.from_numpy(terminated.reshape(-1, 1))
        truncated = torch.from_numpy(truncated.reshape(-1, 1))
        return self._obs_td(obs, **{REWARD: torch.from_numpy(reward.astype(np.float32).reshape(-1, 1)),
                                    TERMINATED: terminated, TRUNCATED: truncated, DONE: terminated | truncated})

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seed the workers' random resets without resetting them, as ``ParallelEnv.set_seed`` does:
        worker 0 gets ``seed``, each next one torchrl's ``seed_generator`` of the previous (all the
        same with ``static_seed``). Returns the seed that follows the last worker's."""
        seeds = []
        for _ in range(self.batch_size[0]):
            seeds.append(None if seed is None else int(seed))
            if seed is not None and not static_seed:
                seed = seed_generator(seed)
        self._venv.set_attr("core_seed", seeds)
        return seed

    def _set_seed(self, seed: int | None):
        return self.set_seed(seed)

    def close(self, *, raise_if_closed: bool = True):
        """Stop the workers. A pool with a dead or hung worker is terminated instead, without raising."""
        venv, self._venv = getattr(self, "_venv", None), None
        if venv is not None:
            try:
                venv.close(timeout=min(self.timeout, 30.0))
            except Exception:  # noqa: BLE001 - a dead worker's pipe: terminate what is left
                for proc in venv.processes:
                    if proc.is_alive():
                        proc.kill()
                    proc.join(5)
                venv.closed = True
        return super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return (f"TaskVectorEnv(task={self.task_name!r}, num_workers={self.batch_size[0]}, cameras={self.cameras}, "
                f"image_size={self.image_size}, max_steps={self.max_steps})")


def make_vector_env(name: str, num_workers: int = 2, *, seed: int | None = None, device="cpu",
                    **cfg) -> TaskVectorEnv:
    """``num_workers`` copies of a task in gymnasium ``AsyncVectorEnv`` workers, as a torchrl env.

    Args:
        name: task name from :func:`tasks.list_tasks`.
        num_workers: worker processes (batch size ``[num_workers]``).
        seed: seeds the workers like ``ParallelEnv.set_seed`` (worker 0 ``seed``, then torchrl's
            ``seed_generator`` chain), so their random resets differ.
        device: device of the output tensors.
        **cfg: as for :func:`tasks.make_env` (``cameras``, ``image_size``, ``max_steps``, ...).
    """
    import tasks

    tasks.task_class(name)  # an unknown name fails here, before any worker is spawned
    env = TaskVectorEnv(name, num_workers, device=device, **cfg)
    if seed is not None:
        env.set_seed(seed)
    return env
