"""Several simulated tasks in worker processes through gymnasium's ``AsyncVectorEnv``, as a torchrl env.

:class:`TaskVectorEnv` is a torchrl ``EnvBase`` of batch size ``[num_workers]`` with exactly the keys,
dtypes and specs of :class:`tasks.torchrl_env.TaskEnv` stacked along the batch. Its workers are
gymnasium's (``gymnasium.vector.AsyncVectorEnv``: spawned processes, observations written into shared
memory, commands and small results over pipes, a parent that blocks on the pipes instead of polling).
Each worker runs the task's gymnasium env (:class:`tasks.gym_env.TaskGymEnv`, the same simulator core),
so a worker step is the simulator plus a few dict writes, where torchrl's ``ParallelEnv`` worker also
copies and updates TensorDicts on both sides of every step. It is the batched env to use when
throughput matters (``python -m benchmarks.sim_step`` measures both). Differences from ``ParallelEnv``:
no per-worker devices, and ``set_variation`` is broadcast to every worker (as ``ParallelEnv`` does).

Autoreset is off (gymnasium's ``AutoresetMode.DISABLED``): torchrl drives resets, partial resets
included (``"_reset"`` masks map to gymnasium's ``reset_mask``), so rollouts, collectors and
``step_and_maybe_reset`` work as with any torchrl env.

Example:
    >>> from tasks import make_vector_env
    >>> env = make_vector_env("reach_block", 2, seed=0)      # doctest: +SKIP
    >>> env.rollout(10).batch_size                            # doctest: +SKIP
    torch.Size([2, 10])
"""

from __future__ import annotations

import functools

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase
from torchrl._utils import seed_generator

from mvp_tr.keys import (ACTION, DONE, OBSERVATION, REWARD, SAFETY_VIOLATION, STATE, SUCCESS, TERMINATED, TRUNCATED,
                         VARIATION, image_key)

__all__ = ["TaskVectorEnv", "make_vector_env"]

_IMAGE, _STATE = image_key()[1], STATE[1]


def _gym_task(name: str, cfg: dict):
    """Runs in a worker: the task's gymnasium env, unwrapped (no checker / order-enforcing wrappers)."""
    from tasks.gym_env import TaskGymEnv

    return TaskGymEnv(name, **cfg)


class TaskVectorEnv(EnvBase):
    """``num_workers`` copies of a task stepping in parallel worker processes (see the module docstring).

    Args:
        name: task name from :func:`tasks.list_tasks`.
        num_workers: worker processes (the batch size).
        device: device of the output tensors.
        context: multiprocessing start method of the workers (``"spawn"``: safe with EGL and torch).
        **cfg: as for :func:`tasks.make_core` (``cameras``, ``image_size``, ``max_steps``,
            ``render_quality``, ``max_delta``, ...).

    Scripts that build one need an ``if __name__ == "__main__":`` guard (spawned workers).
    """

    batch_locked = True

    def __init__(self, name: str, num_workers: int = 2, *, device="cpu", context: str = "spawn", **cfg):
        import tasks
        from tasks.torchrl_env import TaskEnv

        num_workers = int(num_workers)
        if num_workers < 1:
            raise ValueError(f"num_workers={num_workers}; need at least 1")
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
        self._venv = gymnasium.vector.AsyncVectorEnv(
            [functools.partial(_gym_task, name, dict(cfg)) for _ in range(num_workers)], shared_memory=True,
            copy=False, context=context, autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)
        self._false = torch.zeros(num_workers, 1, dtype=torch.bool)

    # ---- attributes forwarded to every worker --------------------------------------------------
    def set_variation(self, k: int | None) -> None:
        """Fix every worker's next resets to evaluation variation ``k`` in [0, 16) (``None``: random)."""
        self._venv.call("set_variation", k)

    def safety_counts(self) -> list[dict]:
        """Each worker's safety-layer intervention counts (``SafetyLayer.counts``)."""
        return list(self._venv.get_attr("safety_counts"))

    # ---- EnvBase -------------------------------------------------------------------------------
    def _obs_td(self, obs: dict, success, violation, **extra) -> TensorDict:
        # The shared-memory arrays are overwritten by the next step: copy once, then build the nested
        # TensorDict unvalidated (every entry has its spec's dtype and shape by construction).
        new, size = TensorDict._new_unsafe, self.batch_size
        images = new({cam: torch.from_numpy(img.copy()) for cam, img in obs["image"].items()}, batch_size=size)
        observation = new({_IMAGE: images, _STATE: torch.from_numpy(obs["state"].copy())}, batch_size=size)
        td = new({OBSERVATION: observation, VARIATION: torch.from_numpy(obs["variation"].copy()),
                  SUCCESS: success, SAFETY_VIOLATION: violation, **extra}, batch_size=size)
        return td if self.device is None or self.device.type == "cpu" else td.to(self.device)

    def _flags(self, infos: dict, key: str) -> torch.Tensor:
        value = infos.get(key)
        if value is None:
            return self._false.clone()
        return torch.from_numpy(np.asarray(value, dtype=bool).reshape(-1, 1).copy())

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        options = None
        if mask is not None:
            mask = mask.reshape(self.batch_size[0], -1).any(-1).cpu().numpy()
            options = None if mask.all() else {"reset_mask": mask}
        obs, _ = self._venv.reset(options=options)
        false = self._false
        return self._obs_td(obs, false.clone(), false.clone(),
                            **{DONE: false.clone(), TERMINATED: false.clone(), TRUNCATED: false.clone()})

    def _step(self, tensordict: TensorDict) -> TensorDict:
        action = tensordict.get(ACTION).detach().cpu().numpy()
        obs, reward, terminated, truncated, infos = self._venv.step(action)
        terminated = torch.from_numpy(terminated.reshape(-1, 1))
        truncated = torch.from_numpy(truncated.reshape(-1, 1))
        return self._obs_td(obs, self._flags(infos, SUCCESS), self._flags(infos, SAFETY_VIOLATION),
                            **{REWARD: torch.from_numpy(reward.astype(np.float32).reshape(-1, 1)),
                               TERMINATED: terminated, TRUNCATED: truncated, DONE: terminated | truncated})

    def _step_proc_data(self, next_tensordict_out):
        # as TaskEnv: _step writes every reward / done key at its spec's shape
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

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
        if getattr(self, "_venv", None) is not None:
            self._venv.close()
            self._venv = None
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
        seed: seeds the workers ``seed, seed + 1, ...`` so their random resets differ.
        device: device of the output tensors.
        **cfg: as for :func:`tasks.make_env` (``cameras``, ``image_size``, ``max_steps``, ...).
    """
    import tasks

    tasks.task_class(name)  # an unknown name fails here, before any worker is spawned
    env = TaskVectorEnv(name, num_workers, device=device, **cfg)
    if seed is not None:
        env.set_seed(seed)
    return env
