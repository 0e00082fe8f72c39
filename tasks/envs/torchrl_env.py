"""torchrl adapter: :class:`TaskEnv`, an ``EnvBase`` (batch size ``[]``) over a :class:`tasks.sim.ArmTask`."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from mvp_tr.core.keys import (ACTION, DONE, OBSERVATION, RANDOM_VARIATION, PRIVILEGED, REWARD, SAFETY_VIOLATION, STATE,
                              SUCCESS,
                              TERMINATED, TRUNCATED, VARIATION, image_key, variation_id)
from tasks.sim import ArmTask

__all__ = ["TaskEnv"]

_IMAGE, _STATE = image_key()[1], STATE[1]  # the nested names under "observation"


class TaskEnv(EnvBase):
    """A simulated xArm7 task as a torchrl env. Build it with :func:`tasks.make_env`.

    Keys (``docs/design.md``): ``("observation", "image", cam)`` uint8 ``[H, W, 3]`` per camera
    (torchrl's pixel layout, as ``GymEnv(from_pixels=True)``: ``ToTensorImage`` makes it float ``[3, H, W]``),
    ``("observation", "state")`` float32 ``[8]`` (7 joint positions in rad + gripper 0 open .. 1 closed),
    ``"variation"`` int64 ``[1]`` (-1 for random resets, k for test variation k, 16 + k for val
    variation k: :func:`mvp_tr.core.keys.variation_id`), ``"action"`` float32 ``[8]`` delta target bounded
    by the per-step cap, ``"reward"`` float32 ``[1]`` (1 on success), ``"done"/"terminated"/"truncated"``,
    ``"success"`` and ``"safety_violation"`` bool ``[1]``; a simulated task that declares its
    privileged state (``core.privileged_names``) adds ``("observation", "privileged")`` float32 ``[P]``.

    Args:
        core: the simulator task.
        device: device of the output tensors.

    Example:
        >>> from tasks import make_env
        >>> env = make_env("reach_block")
        >>> env.set_variation(0)
        >>> env.reset()["variation"]
        tensor([0])

    ``reset(variation=k, split="val")`` does the same as ``set_variation(k, split="val")`` followed
    by ``reset()``; through torchrl's ``ParallelEnv.reset(list_of_kwargs=[...])`` it gives each
    worker its own variation (how :func:`mvp_tr.evaluate.evaluate_protocol` runs N trials at once).
    """

    batch_locked = True

    def __init__(self, core: ArmTask, device="cpu"):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.core = core
        size, dev = core.config.image_size, self.device
        flag = lambda: Binary(n=1, shape=(1,), dtype=torch.bool, device=dev)  # noqa: E731
        obs = Composite(device=dev)
        for cam in core.config.cameras:
            obs[image_key(cam)] = Bounded(low=0, high=255, shape=(size, size, 3), dtype=torch.uint8, device=dev)
        obs[STATE] = Unbounded(shape=(core.state_dim,), dtype=torch.float32, device=dev)
        if core.privileged_names:  # a simulated task: the expert's state, for the oracle_state contender
            obs[PRIVILEGED] = Unbounded(shape=(len(core.privileged_names),), dtype=torch.float32, device=dev)
        obs[VARIATION] = Bounded(low=RANDOM_VARIATION, high=variation_id(core.num_val_variations - 1, "val"),
                                 shape=(1,), dtype=torch.int64, device=dev)
        obs[SUCCESS] = flag()
        obs[SAFETY_VIOLATION] = flag()
        self.observation_spec = obs
        cap = torch.as_tensor(core.safety.cap, dtype=torch.float32)
        self.action_spec = Bounded(low=-cap, high=cap, shape=(core.action_dim,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite({k: flag() for k in (DONE, TERMINATED, TRUNCATED)}, device=dev)

    # ---- public attributes -----------------------------------------------------------------------
    @property
    def task_name(self) -> str:
        return self.core.name

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.core.config.cameras

    @property
    def image_size(self) -> int:
        return self.core.config.image_size

    @property
    def state_dim(self) -> int:
        return self.core.state_dim

    @property
    def action_dim(self) -> int:
        return self.core.action_dim

    @property
    def max_steps(self) -> int:
        return self.core.max_steps

    @property
    def num_variations(self) -> int:
        return self.core.num_variations

    @property
    def num_val_variations(self) -> int:
        return self.core.num_val_variations

    @property
    def safety(self):
        """The :class:`tasks.safety.SafetyLayer` every action goes through (``.counts`` per kind)."""
        return self.core.safety

    def set_variation(self, k: int | None, split: str = "test") -> None:
        """Fix the next resets to variation ``k`` of ``split``; ``None`` restores random resets.

        Args:
            k: test variation in [0, 16) (reported), val variation in [0, 9) (where defaults are
                chosen), or None.
            split: ``"test"`` or ``"val"``.

        Raises:
            ValueError: an unknown split, or ``k`` not an int in the split's range or None.
        """
        self.core.set_variation(k, split)

    # ---- EnvBase -------------------------------------------------------------------------------
    def _flag(self, value: bool) -> torch.Tensor:
        return torch.tensor([value], dtype=torch.bool, device=self.device)  # [1]

    def _obs_td(self, obs: dict, success: bool, violation: bool, **extra) -> TensorDict:
        images = {cam: torch.from_numpy(img) for cam, img in obs["image"].items()}  # uint8 [H, W, 3]
        observation = {_IMAGE: images, _STATE: torch.from_numpy(obs["state"])}
        if "privileged" in obs:
            observation[PRIVILEGED[1]] = torch.from_numpy(obs["privileged"])
        return TensorDict({
            OBSERVATION: observation,
            VARIATION: torch.tensor([obs["variation"]], dtype=torch.int64),
            SUCCESS: self._flag(success), SAFETY_VIOLATION: self._flag(violation), **extra,
        }, batch_size=self.batch_size, device=self.device)

    def safety_counts(self) -> dict[str, int]:
        """A copy of the safety layer's intervention counts (a method, so ``ParallelEnv`` workers answer it)."""
        return dict(self.core.safety.counts)

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        if "variation" in kwargs:  # reset(variation=k[, split=...]): set_variation, then reset
            self.core.set_variation(kwargs.pop("variation"), kwargs.pop("split", "test"))
        if kwargs:
            hint = "split= needs variation=" if set(kwargs) == {"split"} else "it takes variation= and split="
            raise TypeError(f"TaskEnv.reset() got unexpected keyword arguments {sorted(kwargs)}; {hint}")
        return self._obs_td(self.core.reset(), False, False,
                            **{DONE: self._flag(False), TERMINATED: self._flag(False), TRUNCATED: self._flag(False)})

    def _step(self, tensordict: TensorDict) -> TensorDict:
        obs, reward, terminated, truncated, info = self.core.step(tensordict.get(ACTION).detach().cpu().numpy())
        return self._obs_td(obs, info["success"], info["safety_violation"],
                            **{REWARD: torch.tensor([reward], dtype=torch.float32),
                               TERMINATED: self._flag(terminated), TRUNCATED: self._flag(truncated),
                               DONE: self._flag(terminated or truncated)})

    def _set_seed(self, seed: int | None):
        self.core.seed(None if seed is None else int(seed))
        return seed

    def close(self, *, raise_if_closed: bool = True):
        self.core.close()
        return super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return (f"TaskEnv(task={self.task_name!r}, cameras={self.cameras}, image_size={self.image_size}, "
                f"max_steps={self.max_steps}, variation={self.core.variation}, split={self.core.split!r})")

