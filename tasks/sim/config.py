"""Task configs: :class:`ViewConfig` (every task), :class:`SimConfig` (every simulated embodiment),
:class:`ArmConfig` (the xArm7). ``tasks.sim.core`` and ``tasks.sim`` re-export them."""

from __future__ import annotations

from dataclasses import dataclass, fields

from mvp_tr.core.keys import CAMERAS
from tasks.robots import ROBOTS
from tasks.sim.render import RENDER_QUALITIES

__all__ = ["ViewConfig", "SimConfig", "ArmConfig"]


@dataclass
class ViewConfig:
    """What every task's config has, simulated here or external: the cameras and the episode limit.

    Args:
        cameras: cameras to render, any of ``("wrist", "table")``.
        image_size: square image side in pixels (16..1024).
        max_steps: episode step limit; ``None`` uses the task's default.
    """

    cameras: tuple[str, ...] = ("wrist",)
    image_size: int = 224
    max_steps: int | None = None

    def __post_init__(self):
        if isinstance(self.cameras, str):
            self.cameras = (self.cameras,)
        self.cameras = tuple(self.cameras)
        bad = [c for c in self.cameras if c not in CAMERAS]
        if not self.cameras or bad or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras={self.cameras!r} is invalid; give distinct names from {CAMERAS}")
        if isinstance(self.image_size, bool) or not isinstance(self.image_size, int) or not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size={self.image_size!r} must be an int in [16, 1024], e.g. 224")
        if self.max_steps is not None and (isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int)
                                           or self.max_steps < 1):
            raise ValueError(f"max_steps={self.max_steps!r} must be a positive int or None")

    @classmethod
    def from_kwargs(cls, task_name: str, **kwargs) -> "ViewConfig":
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - names)
        if unknown:
            raise ValueError(f"unknown option(s) {unknown} for task {task_name!r}; valid: {sorted(names)}")
        return cls(**kwargs)


@dataclass
class SimConfig(ViewConfig):
    """Settings common to every simulated embodiment (pass any of them to ``make_env(..., **cfg)``):
    :class:`ViewConfig`'s, and

    Args:
        render_quality: ``"fast"`` (no shadows, reflections, skybox; offsamples=0) or ``"high"``.
        max_delta: per-step cap on each joint's target change, rad (0.1 rad / 200 ms = 0.5 rad/s).
        joint_margin: rad kept from each joint limit.
        control_dt: control period in s (0.2 = 5 Hz); physics sub-steps fill it.
        timestep: physics time step in s.
        robot_noise: half-width (rad) of the uniform noise on each joint around the centre pose
            for random training resets.
        robot: ``"builtin"`` (the package's own model) or ``"menagerie"`` (MuJoCo Menagerie's model
            from a local copy; see :mod:`tasks.robots.menagerie`).
        menagerie_path: the Menagerie checkout (or the robot's folder in it) for ``robot="menagerie"``;
            ``None`` reads ``$MVP_TR_MENAGERIE``.
    """

    render_quality: str = "fast"
    max_delta: float = 0.1
    joint_margin: float = 0.05
    control_dt: float = 0.2
    timestep: float = 0.004
    robot_noise: float = 0.1
    robot: str = "builtin"
    menagerie_path: str | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.render_quality not in RENDER_QUALITIES:
            raise ValueError(f"render_quality={self.render_quality!r}; choose one of {RENDER_QUALITIES}")
        substeps = self.control_dt / self.timestep
        if self.timestep <= 0 or substeps < 1 or abs(substeps - round(substeps)) > 1e-6:
            raise ValueError(f"control_dt={self.control_dt} must be a positive multiple of timestep={self.timestep}")
        if not 0.0 <= self.robot_noise <= 0.5:
            raise ValueError(f"robot_noise={self.robot_noise} rad must be in [0, 0.5]")
        if self.robot not in ROBOTS:
            raise ValueError(f"robot={self.robot!r} is unknown; choose 'builtin' (default) or 'menagerie'")

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.timestep))


@dataclass
class ArmConfig(SimConfig):
    """Settings of the xArm7 table-top tasks: :class:`SimConfig`'s, and

    Args:
        gripper_max_delta: per-step cap on the normalised gripper command (0 open .. 1 closed).
        joint_table: ``"X4"`` (standard) or ``"X4_1305"`` (serial numbers 1305-8499).

    ``joint_margin`` is kept from each limit of the xArm7 joint table, ``timestep`` 0.004 s gives
    50 sub-steps per control step; ``robot="menagerie"`` loads ``ufactory_xarm7``.
    """

    gripper_max_delta: float = 0.25
    joint_table: str = "X4"
