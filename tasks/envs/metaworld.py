"""MetaWorld v3 tasks as pipeline tasks: ``task=metaworld/<name>`` (the ``[metaworld]`` extra).

``tasks.task_class("metaworld/drawer-open")`` resolves here on first use; every MetaWorld v3 task
works (:func:`list_metaworld_tasks`), the five of R3M's evaluation are ``drawer-open``,
``button-press-topdown``, ``assembly``, ``bin-picking`` and ``hammer``. A core is
:class:`MetaWorldTask` (:class:`tasks.envs.from_gymnasium.ExternalCore` over MetaWorld's
goal-observable env), so ``make_env``, ``make_env(num_envs=N)``, the gymnasium ids and the
expert path work as for the project's own tasks. What maps to what:

- cameras: ``wrist`` is MetaWorld's ``gripperPOV`` (on the hand, looking past the fingers),
  ``table`` is its ``corner`` camera turned 180 degrees (MuJoCo renders that camera upside down);
  uint8 ``[H, W, 3]`` at ``image_size`` through :class:`tasks.sim.render.CameraRenderer`;
- ``("observation", "state")``: float32 ``[4]``, MetaWorld's robot part of the observation: hand
  (end-effector) xyz in m and the gripper opening (0 closed .. 1 open); no object or goal;
- action: MetaWorld's 4-d command (hand xyz displacement x 1 cm, gripper effort) in [-1, 1],
  through :class:`tasks.safety.JointSafetyLayer`: clipped into [-1, 1]; a NaN or mis-shaped
  action holds the hand (zero displacement) with the last gripper command and flags the episode;
- success: MetaWorld's ``info["success"]``; the episode ends at the first success or after
  ``max_steps`` (default :data:`DEFAULT_MAX_STEPS`: 200 steps, 300 for bin-picking, whose expert
  needs more than 200 on ~2% of starts; MetaWorld's own limit is 500);
- start states: MetaWorld's public benchmark API, ``metaworld.MT1(name, seed=s).train_tasks`` (50
  start states, object and goal positions drawn by MetaWorld from its own box) and
  ``env.set_task(task)``. Test variation k is ``MT1(name, seed=1_000_000_000).train_tasks[k]``,
  validation variation k is ``train_tasks[16 + k]`` of the same benchmark; random training resets
  go through ``MT1(name, seed=b).train_tasks`` in order, a new ``b`` from the core's RNG every 50
  resets (never 1_000_000_000), so they are random, reproducible from the seed, and never an
  evaluation start (:attr:`MetaWorldTask.start` is ``(b, index)``);
- demos: MetaWorld's own scripted policy (``metaworld.policies``) on the privileged observation,
  its action clipped into [-1, 1] (:class:`MetaWorldExpert`).

MetaWorld 3.1.1 pins ``mujoco==3.3.0`` and fails under mujoco 4 at construction, so it lives in a
venv of its own: ``pip install -e '.[metaworld]' -c constraints-metaworld.txt`` (docs/external.md).

Example:
    >>> import tasks
    >>> env = tasks.make_env("metaworld/drawer-open", image_size=64, seed=0)
    >>> env.set_variation(0)
    >>> td = env.rollout(200, policy=tasks.expert("metaworld/drawer-open")(env), break_when_any_done=True)
    >>> bool(td["next", "success"][-1])
    True
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass

import numpy as np

from mvp_tr.core.errors import UserError
from mvp_tr.core.gym_ids import register_gym_id
from mvp_tr.core.keys import NUM_VAL_VARIATIONS, NUM_VARIATIONS
from tasks.envs.from_gymnasium import ExternalConfig, ExternalCore
from tasks.sim.render import RENDER_QUALITIES, CameraRenderer

__all__ = ["PREFIX", "CAMERA_MAP", "R3M_TASKS", "DEFAULT_MAX_STEPS", "EVALUATION_SEED", "MetaWorldConfig",
           "MetaWorldTask", "MetaWorldExpert", "list_metaworld_tasks", "task_class", "register_gym_ids"]

PREFIX = "metaworld/"
#: the pipeline's camera names -> MetaWorld's cameras (``table`` is turned 180 degrees)
CAMERA_MAP = {"wrist": "gripperPOV", "table": "corner"}
_TURNED = frozenset({"table"})
#: the five MetaWorld tasks of R3M's evaluation
R3M_TASKS = ("assembly", "bin-picking", "button-press-topdown", "drawer-open", "hammer")
#: episode step limit per task when ``max_steps`` is not given (the rest: 200); each expert needs
#: fewer on every fixed variation and on 100 random resets (docs/external.md)
DEFAULT_MAX_STEPS = {"bin-picking": 300}
#: ``metaworld.MT1(name, seed=EVALUATION_SEED).train_tasks``: [0, 16) test, [16, 25) val variations
EVALUATION_SEED = 1_000_000_000
_STARTS_PER_SEED = 50  # MT1 makes 50 start states per benchmark seed
MAX_HAND_START = 0.15  # m: MetaWorldConfig.hand_start's limit (the hand stays above the table, in reach)
INSTALL = "pip install -e '.[metaworld]' -c constraints-metaworld.txt (in its own venv: it pins mujoco==3.3.0)"


def _metaworld():
    try:
        import metaworld  # noqa: F401
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
        from metaworld.policies import ENV_POLICY_MAP
    except ImportError as e:
        raise UserError(f"MetaWorld tasks need the [metaworld] extra ({e}): {INSTALL}") from None
    return ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE, ENV_POLICY_MAP


def _start_states(short: str, seed: int) -> list:
    """MetaWorld's 50 start states (``metaworld.types.Task``) of ``MT1(<short>-v3, seed=seed)``.

    MT1 seeds numpy's global RNG for the draw and restores it afterwards, so this is a pure
    function of ``seed`` (~0.6 s: MetaWorld resets a scratch env 50 times).
    """
    import metaworld

    return metaworld.MT1(f"{short}-v3", seed=seed).train_tasks


@functools.cache
def _evaluation_starts(short: str) -> tuple:
    return tuple(_start_states(short, EVALUATION_SEED)[:NUM_VARIATIONS + NUM_VAL_VARIATIONS])


def list_metaworld_tasks() -> list[str]:
    """Every MetaWorld v3 task with a scripted policy, as pipeline names (``metaworld/drawer-open`` ...).

    Example:
        >>> "metaworld/hammer" in list_metaworld_tasks()
        True
    """
    envs, policies = _metaworld()
    names = {k[:-len("-v3-goal-observable")] for k in envs}
    return sorted(PREFIX + n for n in names if f"{n}-v3" in policies)


@dataclass
class MetaWorldConfig(ExternalConfig):
    """Settings of a MetaWorld task: :class:`tasks.envs.from_gymnasium.ExternalConfig`'s, ``max_steps``
    at most 500 (MetaWorld's own limit), and

    Args:
        render_quality: ``"fast"`` (no shadows, reflections, skybox; offsamples=0) or ``"high"``.
        hand_start: a wider start distribution (m): 0 keeps MetaWorld's fixed hand start; ``h > 0``
            draws the hand's start from the box MetaWorld's start +- ``h`` in x and y and +- ``h / 2``
            in z, as a pure function of the start state (its MT1 seed and index), so every fixed
            variation keeps one start. The objects, the goal and MetaWorld's success signal are
            MetaWorld's own.
    """

    render_quality: str = "fast"
    hand_start: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        if self.max_steps is not None and self.max_steps > 500:
            raise ValueError(f"max_steps={self.max_steps} is over MetaWorld's limit of 500 steps per episode")
        if self.render_quality not in RENDER_QUALITIES:
            raise ValueError(f"render_quality={self.render_quality!r}; choose one of {RENDER_QUALITIES}")
        if not (0.0 <= self.hand_start <= MAX_HAND_START):
            raise ValueError(f"hand_start={self.hand_start} m is outside [0, {MAX_HAND_START}]; pick e.g. 0.1")


class MetaWorldTask(ExternalCore):
    """One MetaWorld v3 task as a pipeline core (see the module docstring); build it with
    ``tasks.make_sim("metaworld/<name>")`` or ``tasks.make_env``.

    Args:
        config: a :class:`MetaWorldConfig`.
        seed: seed of the random training resets.

    Example:
        >>> from tasks import make_sim
        >>> core = make_sim("metaworld/hammer", cameras=("wrist", "table"), image_size=64)
        >>> obs = core.reset()
        >>> obs["state"].shape, obs["image"]["table"].shape
        ((4,), (64, 64, 3))
    """

    name = "metaworld"
    metaworld_name = ""
    config_class = MetaWorldConfig
    embodiment = "sawyer"
    default_max_steps = 200
    state_dim = 4
    action_dim = 4

    def __init__(self, config: MetaWorldConfig | None = None, seed: int | None = None):
        if not self.metaworld_name:
            raise TypeError("build a MetaWorld task through tasks.make_sim('metaworld/<name>')")
        envs, _ = _metaworld()
        # seed=0: MetaWorld's constructor then restores numpy's global RNG (it resets once inside)
        env = envs[f"{self.metaworld_name}-v3-goal-observable"](seed=0)
        self._hand_home = np.array(env.unwrapped.hand_init_pos, dtype=np.float64)  # MetaWorld's own hand start
        self._renderer: CameraRenderer | None = None
        self._training: tuple[int, list] | None = None  # (MT1 seed, its 50 start states) of the training resets
        self._next_training = 0  # index of the next training reset's start in that list
        self.start_observation: np.ndarray | None = None
        super().__init__(env, config, seed=seed)

    def seed(self, seed: int | None) -> None:
        """Reseed the random training resets (the next one starts a new batch of MetaWorld starts)."""
        super().seed(seed)
        self._training = None

    def _start_of(self, variation: int | None, split: str) -> tuple[int, int]:
        """``(MT1 seed, index into its train_tasks)`` of a fixed variation or of the next training reset."""
        if variation is not None:
            return EVALUATION_SEED, variation + (NUM_VARIATIONS if split == "val" else 0)
        if self._training is None or self._next_training == _STARTS_PER_SEED:
            while (b := int(self.rng.integers(0, 2**31 - 1))) == EVALUATION_SEED:
                pass
            self._training, self._next_training = (b, _start_states(self.metaworld_name, b)), 0
        self._next_training += 1
        return self._training[0], self._next_training - 1

    def _reset_env(self, start: tuple[int, int]) -> tuple:
        seed, index = start
        states = _evaluation_starts(self.metaworld_name) if seed == EVALUATION_SEED else self._training[1]
        self.env.set_task(states[index])
        self.env.unwrapped.hand_init_pos = self.hand_start_of(start)
        obs, info = self.env.reset()
        self.start_observation = np.array(obs, dtype=np.float64)  # [39]
        return obs, info

    def hand_start_of(self, start: tuple[int, int]) -> np.ndarray:
        """The hand's start ``[3]`` (m) for a start state ``(MT1 seed, index)``: MetaWorld's own with
        ``hand_start=0``, else drawn from its box (see :class:`MetaWorldConfig`)."""
        h = self.config.hand_start
        if h == 0.0:
            return self._hand_home.copy()
        offset = np.random.default_rng(list(start)).uniform(-1.0, 1.0, size=3) * np.array([h, h, h / 2])
        return self._hand_home + offset

    @property
    def start_vector(self) -> np.ndarray:
        """Object poses and goal of the current episode's start, m: MetaWorld's first observation
        without the hand (``obs[4:18]`` and ``obs[36:39]``), ``[17]``."""
        return np.concatenate([self.start_observation[4:18], self.start_observation[36:]])

    def state_of(self, obs) -> np.ndarray:
        return np.asarray(obs[:4], dtype=np.float32)  # hand xyz + gripper opening

    #: what MetaWorld's scripted policies read: the current frame of its observation (hand, gripper
    #: opening, both objects' position and quaternion) and the goal, without the previous frame
    privileged_names = ("hand_x", "hand_y", "hand_z", "gripper",
                        *(f"obj{i}_{c}" for i in (1, 2) for c in ("x", "y", "z", "qw", "qx", "qy", "qz")),
                        "goal_x", "goal_y", "goal_z")

    def privileged_state(self) -> np.ndarray:
        """``[21]``: ``obs[:18]`` and the goal ``obs[36:39]`` of MetaWorld's last observation."""
        obs = np.asarray(self.env_obs, dtype=np.float32)
        return np.concatenate([obs[:18], obs[36:39]])

    def is_success(self, obs, info) -> bool:
        return bool(info["success"])

    def hold_action(self) -> np.ndarray:
        """Zero hand displacement with the last gripper command (holding a grasped object)."""
        return np.array([0.0, 0.0, 0.0, self._last_command[3]])

    @property
    def renderer(self) -> CameraRenderer:
        if self._renderer is None:
            self._renderer = CameraRenderer(self.env.model, tuple(CAMERA_MAP[c] for c in self.config.cameras),
                                            self.config.image_size, self.config.render_quality)
        return self._renderer

    def render(self) -> dict[str, np.ndarray]:
        frames = self.renderer.render(self.env.data)
        out = {}
        for cam in self.config.cameras:
            img = frames[CAMERA_MAP[cam]]  # [H, W, 3]
            out[cam] = np.ascontiguousarray(img[::-1, ::-1]) if cam in _TURNED else img
        return out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()


def _core_of(env):
    core = getattr(env, "unwrapped", env)  # gymnasium wrappers do not forward attributes
    core = getattr(core, "core", core)     # TaskEnv / TaskGymEnv (and torchrl TransformedEnv, which forwards)
    if not isinstance(core, MetaWorldTask):
        raise ValueError(f"a MetaWorld expert needs a single MetaWorld task env, got {type(env).__name__}")
    return core


class MetaWorldExpert:
    """MetaWorld's scripted policy for the task, on the privileged observation, clipped into [-1, 1].

    Args:
        env: the env to act on (``TaskEnv``, the gymnasium env or a :class:`MetaWorldTask`).

    Example:
        >>> import tasks
        >>> env = tasks.make_env("metaworld/button-press-topdown", image_size=32)
        >>> env.set_variation(1)
        >>> td = env.rollout(200, policy=tasks.expert("metaworld/button-press-topdown")(env))
        >>> bool(td["next", "success"].any())
        True
    """

    def __init__(self, env):
        self.core = _core_of(env)
        _, policies = _metaworld()
        self.policy = policies[f"{self.core.metaworld_name}-v3"]()

    def act(self) -> np.ndarray:
        """The next action ``[4]`` float32."""
        return np.clip(self.policy.get_action(self.core.env_obs), -1.0, 1.0).astype(np.float32)

    def __call__(self, tensordict):
        """torchrl policy: writes ``"action"`` into ``tensordict`` and returns it."""
        import torch

        tensordict.set("action", torch.as_tensor(self.act(), device=tensordict.device))
        return tensordict


def _camel(name: str) -> str:
    return "".join(part.capitalize() for part in re.split(r"[-_]", name))


def _gym_id(name: str) -> str:
    return f"mvp_tr/MetaWorld{_camel(name)}-v0"


@functools.cache
def _task_class(short: str) -> type[MetaWorldTask]:
    cls = type(f"MetaWorld{_camel(short)}", (MetaWorldTask,),
               {"name": PREFIX + short, "metaworld_name": short, "expert_class": MetaWorldExpert,
                "gym_id": _gym_id(short), "default_max_steps": DEFAULT_MAX_STEPS.get(short, 200),
                "__module__": __name__})
    register_gym_id(cls.name, gym_id=cls.gym_id, max_episode_steps=cls.default_max_steps)
    return cls


def task_class(name: str) -> type[MetaWorldTask]:
    """The core class of ``metaworld/<name>`` (also registers its gymnasium id ``mvp_tr/MetaWorld<Name>-v0``).

    Raises:
        UserError: the ``[metaworld]`` extra is not installed, or ``name`` is no MetaWorld v3 task
            (the message lists them).

    Example:
        >>> task_class("metaworld/drawer-open").gym_id
        'mvp_tr/MetaWorldDrawerOpen-v0'
    """
    available = list_metaworld_tasks()
    if name not in available:
        raise UserError(f"unknown MetaWorld task {name!r}; available: {available}")
    return _task_class(name[len(PREFIX):])


def register_gym_ids() -> list[str]:
    """Register every MetaWorld task as a gymnasium id (``mvp_tr/MetaWorldDrawerOpen-v0`` ...); returns them.

    Example:
        >>> import gymnasium
        >>> "mvp_tr/MetaWorldHammer-v0" in register_gym_ids()
        True
        >>> env = gymnasium.make("mvp_tr/MetaWorldHammer-v0", image_size=64)
    """
    return [task_class(n).gym_id for n in list_metaworld_tasks()]
