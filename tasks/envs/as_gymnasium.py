"""gymnasium adapter: :class:`TaskGymEnv` over the same :class:`tasks.sim.ArmTask` core.

Every registered task is a gymnasium id ``mvp_tr/<CamelName>-v0`` whose entry point is this class.
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

from mvp_tr.core.keys import RANDOM_VARIATION, variation_id

__all__ = ["TaskGymEnv"]


class TaskGymEnv(gymnasium.Env):
    """A simulated xArm7 task as a ``gymnasium.Env`` with a Dict observation of numpy arrays.

    Observation: ``{"image": {cam: uint8 [H, W, 3]}, "state": float32 [8], "variation": int64 [1]}``.
    Action: float32 ``[8]`` delta joint target (rad) + gripper delta, bounded by the per-step cap.
    ``info`` carries ``success`` and ``safety_violation``. ``reset(options={"variation": k})`` sets the
    test variation (``None`` for random resets) like ``set_variation``;
    ``options={"variation": k, "split": "val"}`` a validation one. ``"variation"`` is the id of
    :func:`mvp_tr.core.keys.variation_id` (val k -> 16 + k).

    Args:
        task: task name from ``tasks.list_tasks()``.
        render_mode: ``None`` or ``"rgb_array"`` (``render()`` returns the first camera, ``[H, W, 3]``).
        **cfg: as for ``tasks.make_sim`` (cameras, image_size, max_steps, render_quality, max_delta, ...).

    Example:
        >>> import gymnasium, tasks
        >>> env = gymnasium.make("mvp_tr/ReachBlock-v0", image_size=64)
        >>> obs, info = env.reset(seed=0)
        >>> obs["image"]["wrist"].shape
        (64, 64, 3)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, task: str = "reach_block", render_mode: str | None = None, **cfg):
        from tasks import make_sim

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}; use None or 'rgb_array'")
        self.core = make_sim(task, **cfg)
        self.render_mode = render_mode
        size = self.core.config.image_size
        self.observation_space = spaces.Dict({
            "image": spaces.Dict({cam: spaces.Box(0, 255, (size, size, 3), np.uint8) for cam in self.core.config.cameras}),
            "state": spaces.Box(-np.inf, np.inf, (self.core.state_dim,), np.float32),
            "variation": spaces.Box(RANDOM_VARIATION, variation_id(self.core.num_val_variations - 1, "val"), (1,),
                                    np.int64),
        })
        cap = self.core.safety.cap.astype(np.float32)
        self.action_space = spaces.Box(-cap, cap, (self.core.action_dim,), np.float32)
        self._last_obs = None
        self._core_seed = None

    def set_variation(self, k: int | None, split: str = "test") -> None:
        """Fix the next resets to variation ``k`` of ``split`` (test [0, 16), val [0, 9); ``None``: random)."""
        self.core.set_variation(k, split)

    @property
    def core_seed(self) -> int | None:
        """The seed last given to the simulator's reset RNG; setting it reseeds without a reset
        (``AsyncVectorEnv.set_attr("core_seed", seeds)`` seeds each worker, see ``tasks.vector``)."""
        return self._core_seed

    @core_seed.setter
    def core_seed(self, seed: int | None) -> None:
        self._core_seed = seed
        self.core.seed(seed)

    @property
    def safety_counts(self) -> dict:
        """Safety-layer interventions so far by kind (a copy of ``SafetyLayer.counts``)."""
        return dict(self.core.safety.counts)

    def _obs(self, obs: dict) -> dict:
        self._last_obs = obs
        return {"image": obs["image"], "state": obs["state"],
                "variation": np.array([obs["variation"]], dtype=np.int64)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.core_seed = seed
        if options and "variation" in options:
            self.core.set_variation(options["variation"], options.get("split", "test"))
        return self._obs(self.core.reset()), {"success": False, "safety_violation": False}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.core.step(action)
        info = {"success": info["success"], "safety_violation": info["safety_violation"]}
        return self._obs(obs), reward, terminated, truncated, info

    def render(self):
        if self._last_obs is None:
            return None
        first = self.core.config.cameras[0]
        return self._last_obs["image"][first]

    def close(self):
        self.core.close()
