"""Any gymnasium env as a pipeline task: :class:`GymAdapter` (a core with the :class:`tasks.sim.TaskCore`
surface) and :func:`make_gym_env` (a torchrl env with the pipeline's keys).

For envs nobody here wrote (gymnasium's MuJoCo envs, gymnasium-robotics' Adroit door, a lab's own
env) and demos that come from elsewhere (teleoperation, another project's scripts), written in the
project's episode format (``mvp_tr.data.EpisodeWriter``; ``docs/external.md``). What the adapter maps:

- the frame of ``env.render()`` (``render_mode="rgb_array"``) -> ``("observation", "image", camera)``
  uint8 ``[H, W, 3]`` at ``image_size`` (resized with area interpolation when the env renders
  another size), under one of the pipeline's camera names (``wrist`` or ``table``; the name is a
  label, the env decides what its camera sees);
- a user-chosen slice, index list or function of the observation -> ``("observation", "state")``;
- ``info["success"]`` (or a user function) -> ``("next", "success")``; the episode ends at the
  first success (``end_on_success``) or when the env ends it;
- the action through :class:`tasks.safety.JointSafetyLayer`: a NaN or mis-shaped action is held
  (the neutral action, zero clipped into the box) and flags the episode, any other is clipped into
  the env's ``Box`` action space;
- fixed start states: test variation k is ``env.reset(seed=1_000_000_000 + k)``, validation
  variation k ``env.reset(seed=1_000_001_000 + k)``; random training resets draw their seeds from
  the adapter's own RNG and never use those 25 seeds (:func:`variation_seed`).

Example:
    >>> env = make_gym_env("Reacher-v5", camera="table", image_size=64, state=slice(0, 4),
    ...                    success=lambda obs, info: bool(abs(obs[8:10]).max() < 0.01), seed=0)
    >>> env.set_variation(2)
    >>> env.reset()["observation", "image", "table"].shape
    torch.Size([64, 64, 3])
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mvp_tr.core.keys import NUM_VAL_VARIATIONS, NUM_VARIATIONS, RANDOM_VARIATION, SPLITS, variation_id
from tasks.safety import JointSafetyLayer
from tasks.sim import ViewConfig, check_variation
from tasks.sim.core import Variations

__all__ = ["ExternalConfig", "ExternalCore", "GymAdapter", "make_gym_env", "variation_seed", "VARIATION_SEEDS"]

#: first ``env.reset`` seed of each split's fixed variations (k adds to it)
VARIATION_SEEDS = {"test": 1_000_000_000, "val": 1_000_001_000}


def variation_seed(k: int, split: str = "test") -> int:
    """The reset seed of fixed variation ``k`` of ``split`` for every external env.

    Example:
        >>> variation_seed(3), variation_seed(3, "val")
        (1000000003, 1000001003)
    """
    if split not in SPLITS:
        raise ValueError(f"split={split!r} is unknown; use one of {SPLITS}")
    n = NUM_VARIATIONS if split == "test" else NUM_VAL_VARIATIONS
    return VARIATION_SEEDS[split] + check_variation(k, n, split)


_EVALUATION_SEEDS = frozenset(VARIATION_SEEDS[s] + k for s, n in (("test", NUM_VARIATIONS), ("val", NUM_VAL_VARIATIONS))
                              for k in range(n))


@dataclass
class ExternalConfig(ViewConfig):
    """Settings of an external env (pass any of them to ``make_env`` / ``make_gym_env``): the
    shared :class:`tasks.sim.ViewConfig` (``cameras``: the pipeline's camera names to emit,
    ``image_size``, ``max_steps``: ``None`` uses the task's default)."""


class ExternalCore(Variations):
    """Base of a core over a gymnasium env: the surface of :class:`tasks.sim.TaskCore` (config,
    name, max_steps, state_dim, action_dim, safety, seed, set_variation, reset, step, render,
    close), so :class:`tasks.envs.torchrl_env.TaskEnv`, :class:`tasks.envs.as_gymnasium.TaskGymEnv` and
    ``ParallelEnv`` take it unchanged.

    Subclasses implement :meth:`_reset_env`, :meth:`state_of`, :meth:`is_success` and :meth:`render`;
    :meth:`hold_action` says what a rejected action becomes, :meth:`_start_of` what a start is.

    Args:
        env: the gymnasium env (already made; the core owns and closes it).
        config: an :class:`ExternalConfig` (or the subclass's ``config_class``).
        seed: seed of the random training resets.
    """

    name: str = "external"
    config_class: type = ExternalConfig
    default_max_steps: int = 200
    expert_class: type | None = None
    num_variations: int = NUM_VARIATIONS
    num_val_variations: int = NUM_VAL_VARIATIONS
    controller_hidden: tuple[int, ...] = (256, 128, 64)
    eval_sets: dict[str, tuple[dict, ...]] = {}  # held-out evaluation conditions (TaskCore's): none
    end_on_success: bool = True

    def __init__(self, env, config: ExternalConfig | None = None, seed: int | None = None):
        from gymnasium import spaces

        self.env = env
        self.config = config or self.config_class()
        self.max_steps = self.config.max_steps or self.default_max_steps
        space = env.action_space
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"{self.name}: the adapter needs a 1-d Box action space, got {space}")
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError(f"{self.name}: the action space {space} is unbounded; wrap the env to give it finite bounds")
        # the action is a command, not a delta: applied to a zero target, the cap max(|low|, |high|)
        # and the bounds [low, high] clip it into the box (and reject NaN / wrong shapes)
        self.safety = JointSafetyLayer(lower=low, upper=high, cap=np.maximum(np.abs(low), np.abs(high)) + 1e-12,
                                       label=f"the action space of {self.name}")
        self.action_dim = self.safety.action_dim
        self._dtype = space.dtype
        self.rng = np.random.default_rng(seed)
        self.variation: int | None = None
        self.split = "test"
        self.current_variation = RANDOM_VARIATION
        self.steps = 0
        self._last_command = self._neutral()
        self.env_obs = None  # the env's own last observation (privileged: experts read it)
        self.start = None  # the current episode's start (_start_of), e.g. its reset seed
        self.state_dim = int(self.state_of(self._reset_env(self._start_of(0, "test"))[0]).size)

    # ---- to implement by each adapter ----------------------------------------------------------
    def _reset_env(self, start) -> tuple:
        raise NotImplementedError  # reset the env to ``start`` (from _start_of); gymnasium's (obs, info)

    def _start_of(self, variation: int | None, split: str):
        """The start of a fixed variation (default: :func:`variation_seed`) or, for ``None``, of a
        random training reset (default: a seed from the core's RNG that is none of those)."""
        if variation is not None:
            return variation_seed(variation, split)
        while (seed := int(self.rng.integers(0, 2**31 - 1))) in _EVALUATION_SEEDS:
            pass  # a training reset never starts from an evaluation state
        return seed

    def state_of(self, obs) -> np.ndarray:
        """Proprio ``[state_dim]`` float32 from the env's observation."""
        raise NotImplementedError

    def is_success(self, obs, info: Mapping) -> bool:
        """Whether the step that gave ``obs`` / ``info`` succeeded."""
        raise NotImplementedError

    def render(self) -> dict[str, np.ndarray]:
        """Every requested camera: ``{camera: uint8 [H, W, 3]}``."""
        raise NotImplementedError

    def hold_action(self) -> np.ndarray:
        """The command sent when an action is rejected: the neutral one (zero clipped into the box)."""
        return self._neutral()

    # ---- shared machinery ------------------------------------------------------------------------
    def _neutral(self) -> np.ndarray:
        return self.safety.clip_target(np.zeros(self.safety.action_dim))

    def reset(self) -> dict:
        """Reset to the fixed variation (or a random training start) and return the first observation."""
        self.start = self._start_of(self.variation, self.split)
        obs, _ = self._reset_env(self.start)
        self.steps = 0
        self.current_variation = variation_id(self.variation, self.split) if self.variation is not None else RANDOM_VARIATION
        self.safety.reset()
        self._last_command = self._neutral()
        return self.observation(obs)

    def step(self, action) -> tuple[dict, float, bool, bool, dict]:
        """One env step with ``action`` through the safety layer.

        Returns:
            ``(obs, reward, terminated, truncated, info)``: the env's reward; ``terminated`` at the
            first success (``end_on_success``) or when the env terminates; ``truncated`` at
            ``max_steps`` or when the env truncates; ``info`` has ``success``, ``safety_violation``
            and ``safety`` (the :class:`tasks.safety.StepReport`).
        """
        command, report = self.safety.apply(action, np.zeros(self.safety.action_dim))
        if report.rejected:
            command = self.hold_action()
        self._last_command = command
        obs, reward, terminated, truncated, info = self.env.step(command.astype(self._dtype))
        self.steps += 1
        success = bool(self.is_success(obs, info))
        terminated = bool(terminated) or (success and self.end_on_success)
        truncated = (not terminated) and (bool(truncated) or self.steps >= self.max_steps)
        info = {"success": success, "safety_violation": self.safety.episode_flagged, "safety": report}
        return self.observation(obs), float(reward), terminated, truncated, info

    def observation(self, obs) -> dict:
        self.env_obs = obs
        state = np.asarray(self.state_of(obs), dtype=np.float32).reshape(-1)  # [state_dim]
        out = {"image": self.render(), "state": state, "variation": self.current_variation}
        if self.privileged_names:  # an adapter that declares it (MetaWorld: object poses and goal)
            out["privileged"] = np.asarray(self.privileged_state(), dtype=np.float32).reshape(-1)
        return out

    def close(self) -> None:
        """Close the env (and its renderer)."""
        self.env.close()


def _resize(frame: np.ndarray, size: int) -> np.ndarray:
    """``[H, W, 3]`` uint8 -> ``[size, size, 3]`` uint8 (area interpolation when the size differs)."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"env.render() must return a uint8 [H, W, 3] frame (render_mode='rgb_array'), "
                         f"got {frame.dtype} {frame.shape}")
    if frame.shape[:2] != (size, size):
        from PIL import Image

        frame = np.asarray(Image.fromarray(np.ascontiguousarray(frame)).resize((size, size), Image.BOX))
    return np.array(frame, order="C")  # [size, size, 3], a fresh writable copy (never the env's buffer)


def _state_fn(state) -> Callable:
    if state is None:
        return lambda obs: np.asarray(obs, dtype=np.float32).reshape(-1)
    if isinstance(state, slice) or (isinstance(state, Sequence) and not isinstance(state, str)):
        index = state if isinstance(state, slice) else list(state)
        return lambda obs: np.asarray(obs, dtype=np.float32).reshape(-1)[index]
    if callable(state):
        return state
    raise ValueError(f"state={state!r} must be None (the whole observation), a slice, a list of indices or a "
                     "function obs -> array")


class GymAdapter(ExternalCore):
    """A gymnasium env with ``render_mode="rgb_array"`` as a pipeline core (see the module docstring).

    Args:
        env: a gymnasium id (made here with ``render_mode="rgb_array"`` and ``env_kwargs``), or a
            function returning the env (module level or ``functools.partial``, so ``ParallelEnv``
            workers can pickle it).
        config: :class:`ExternalConfig`; exactly one camera (the label of the env's ``render()``).
        state: ``None`` (the whole flat observation), a ``slice``, a list of indices, or a function
            ``obs -> array``: what the policy gets as ``("observation", "state")``.
        success: ``None`` reads ``info["success"]`` (an error names the fix if the env has none),
            or a function ``(obs, info) -> bool``.
        name: the task name in reprs and logs (default: the env's id).
        end_on_success: end the episode at its first success (the protocol's trials do).
        env_kwargs: keyword arguments of ``gymnasium.make`` (``width``/``height`` at ``image_size``
            save the resize on gymnasium's MuJoCo envs).
        seed: seed of the random training resets.

    Example:
        >>> core = GymAdapter("InvertedPendulum-v5", ExternalConfig(cameras=("table",), image_size=32),
        ...                   success=lambda obs, info: False)
        >>> core.reset()["image"]["table"].shape, core.state_dim, core.action_dim
        ((32, 32, 3), 4, 1)
    """

    def __init__(self, env, config: ExternalConfig | None = None, *, state=None,
                 success: Callable | None = None, name: str | None = None, end_on_success: bool = True,
                 env_kwargs: Mapping | None = None, seed: int | None = None):
        config = config or ExternalConfig()
        if len(config.cameras) != 1:
            raise ValueError(f"a gymnasium env renders one frame per step: give one camera name, got {config.cameras}")
        if isinstance(env, str):
            import gymnasium

            env_id = env
            env = gymnasium.make(env_id, render_mode="rgb_array", **dict(env_kwargs or {}))
        elif callable(env):
            env_id = getattr(env, "__name__", type(env).__name__)
            env = env()
        else:
            raise TypeError(f"env must be a gymnasium id or a function returning the env, got {type(env).__name__}")
        if getattr(env, "render_mode", None) != "rgb_array":
            env.close()
            raise ValueError(f"{env_id}: the adapter renders with env.render(); make the env with render_mode='rgb_array'")
        self.name = name or getattr(env.spec, "id", None) or env_id
        self.end_on_success = bool(end_on_success)
        self._state = _state_fn(state)
        self._success = success
        super().__init__(env, config, seed=seed)

    def _reset_env(self, start: int) -> tuple:
        return self.env.reset(seed=start)

    def state_of(self, obs) -> np.ndarray:
        return self._state(obs)

    def is_success(self, obs, info: Mapping) -> bool:
        if self._success is not None:
            return bool(self._success(obs, info))
        if "success" not in info:
            raise ValueError(f"{self.name}: info has no 'success' (keys {sorted(info)}); pass "
                             "success=lambda obs, info: ... to make_gym_env")
        return bool(info["success"])

    def render(self) -> dict[str, np.ndarray]:
        return {self.config.cameras[0]: _resize(self.env.render(), self.config.image_size)}


def _make_gym_task_env(env, device="cpu", **kwargs):
    """One :class:`GymTaskEnv` (module level, so spawned ParallelEnv workers can pickle it)."""
    return _gym_task_env_class()(GymAdapter(env, **kwargs), device=device)


@functools.cache
def _gym_task_env_class():
    from tasks.envs.torchrl_env import TaskEnv
    from torchrl.data import Bounded

    class GymTaskEnv(TaskEnv):
        """:class:`TaskEnv` whose action spec is the env's own ``Box`` (the cores' action is a
        command, bounded by ``[low, high]``, not a delta bounded by the per-step cap)."""

        def __init__(self, core, device="cpu"):
            super().__init__(core, device=device)
            import torch

            low = torch.as_tensor(core.safety.lower, dtype=torch.float32)
            high = torch.as_tensor(core.safety.upper, dtype=torch.float32)
            self.action_spec = Bounded(low=low, high=high, shape=(core.action_dim,), dtype=torch.float32,
                                       device=self.device)

    return GymTaskEnv


def make_gym_env(env, *, camera: str = "table", image_size: int = 224, state=None, success: Callable | None = None,
                 max_steps: int | None = None, name: str | None = None, end_on_success: bool = True,
                 env_kwargs: Mapping | None = None, seed: int | None = None, num_envs: int | None = None,
                 device="cpu"):
    """A gymnasium env as a torchrl env with the pipeline's keys (:class:`GymAdapter` in a ``TaskEnv``).

    The result takes ``set_variation(k, split=...)``, ``reset(variation=k)`` and runs under
    :func:`mvp_tr.evaluate.evaluate_protocol` like the project's own tasks.

    Args:
        env: a gymnasium id or a picklable function returning the env (``render_mode="rgb_array"``).
        camera: the pipeline camera name the frames go under (``"wrist"`` or ``"table"``).
        image_size: square frame side in pixels.
        state, success, name, end_on_success, env_kwargs: as for :class:`GymAdapter`.
        max_steps: episode step limit (default 200; the env's own time limit may end it sooner).
        seed: seed of the random training resets (``env.set_seed``).
        num_envs: ``None`` for one env in this process, N for N spawned worker processes
            (torchrl's ``ParallelEnv``; ``state``/``success`` must then be picklable: no lambdas).
        device: device of the output tensors.

    Example:
        >>> env = make_gym_env("Reacher-v5", camera="table", image_size=32, state=[0, 1, 2, 3],
        ...                    success=lambda obs, info: False, max_steps=10, seed=0)
        >>> env.rollout(20)["next", "observation", "state"].shape   # max_steps ends it
        torch.Size([10, 4])
    """
    config = ExternalConfig(cameras=(camera,), image_size=image_size, max_steps=max_steps)
    kwargs = dict(config=config, state=state, success=success, name=name, end_on_success=end_on_success,
                  env_kwargs=env_kwargs)
    if num_envs is None:
        out = _make_gym_task_env(env, device=device, **kwargs)
    else:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} must be None or a positive int")
        from torchrl.envs import ParallelEnv

        from mvp_tr.core.runtime import start_workers

        out = start_workers(ParallelEnv(num_envs, functools.partial(_make_gym_task_env, env, device=device, **kwargs),
                                        mp_start_method="spawn"))
    if seed is not None:
        out.set_seed(seed)
    return out
