"""The scripted expert as a torchrl transform, so experts run inside batched envs' worker processes.

An expert reads privileged simulator state, which lives in the process that owns the simulator.
:class:`ExpertActions` computes the expert's next action wherever the env runs (inside each
``ParallelEnv`` worker) and publishes it as the observation ``"expert_action"``; the parent's
policy is then :func:`copy_expert_action`, which only moves that entry to ``"action"``. With
``make_env(name, num_envs=N, expert_actions=True)`` demos are collected N at a time.

Example:
    >>> import tasks
    >>> env = tasks.make_env("reach_block", image_size=32, seed=0, expert_actions=True)
    >>> td = env.rollout(50, policy=copy_expert_action)
    >>> bool(td["next", "success"].any())
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import Transform

from mvp_tr.core.keys import ACTION

__all__ = ["EXPERT_ACTION", "ExpertActions", "copy_expert_action"]

EXPERT_ACTION = "expert_action"


class ExpertActions(Transform):
    """Write the task expert's next action as ``"expert_action"`` after every reset and step.

    Args:
        expert_class: the task's expert (``tasks.expert(name)``), built on the parent env's
            simulator the first time it is needed.
    """

    def __init__(self, expert_class: type):
        super().__init__(in_keys=[], out_keys=[EXPERT_ACTION])
        self.expert_class = expert_class
        self._expert = None

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._expert is None:
            self._expert = self.expert_class(self.parent.base_env)
        action = torch.as_tensor(self._expert.act(), dtype=torch.float32)  # [action_dim]
        return tensordict.set(EXPERT_ACTION, action.to(tensordict.device) if tensordict.device else action)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[EXPERT_ACTION] = self.parent.action_spec.clone()  # the action's bounds and shape
        return observation_spec


def copy_expert_action(tensordict: TensorDictBase) -> TensorDictBase:
    """The parent-side policy of an env with :class:`ExpertActions`: ``"action" = "expert_action"``."""
    return tensordict.set(ACTION, tensordict.get(EXPERT_ACTION).clone())
