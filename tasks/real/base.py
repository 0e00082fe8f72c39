"""One contract for every real robot, and the registry the recipes find robots in.

:class:`Robot` is what a real robot's task core implements: the lifecycle (``connect``,
``configure``, ``enable``, ``stop``, ``close``), the measured state and an absolute command through
the robot's safety path (``measure``, ``command``, ``hold``), and the task-core surface
:class:`tasks.envs.torchrl_env.TaskEnv` drives (``reset``, ``step``). Building a robot calls
:meth:`Robot.start` (``connect`` then ``configure``); nothing moves before ``reset``.

:func:`register_robot` names a robot once, with its config dataclass, the function that builds its
torchrl env (on the vendor fakes when ``dry_run=True``) and the teleop devices that drive it;
``recipes.deploy``, ``recipes.record`` and teleop look robots up here (:func:`robot_spec`,
:func:`make_robot_env`), so a new robot is a config, a :class:`Robot` subclass, a fake of its vendor
surface and one ``register_robot`` call (docs/real.md, "Adding a robot"). Entries may name their
config and builder as ``"module:attr"`` strings: nothing is imported before the robot is used.

Example:
    >>> sorted(list_robots())
    ['allegro', 'xarm7']
    >>> robot_spec("xarm7").devices
    ('vive', 'keyboard', 'spacemouse', 'kinesthetic')
"""

from __future__ import annotations

import abc
import dataclasses
import difflib
import importlib
import inspect
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from mvp_tr.core.errors import UserError

__all__ = ["Robot", "RobotSpec", "register_robot", "unregister_robot", "robot_spec", "list_robots", "make_robot_env", "robot_core"]


class Robot(abc.ABC):
    """A real robot as a task core (module docstring).

    Subclasses set :attr:`embodiment` (the name its tasks' ``embodiment`` and its registry entry use),
    :attr:`state_dim` and :attr:`action_dim`, and call :meth:`start` at the end of their ``__init__``.

    The latch rule every robot keeps: :meth:`stop` (and any fault that ends an episode) latches; only an
    explicit :meth:`enable` clears it, and :meth:`reset` refuses, naming :attr:`latched`, until then.
    """

    embodiment: ClassVar[str]
    state_dim: ClassVar[int]
    action_dim: ClassVar[int]

    def start(self) -> None:
        """:meth:`connect`, then :meth:`configure`; on any failure :meth:`close` what was opened and re-raise."""
        try:
            self.connect()
            self.configure()
        except BaseException:
            self.close()
            raise

    # ---- lifecycle ----------------------------------------------------------------------------------
    @abc.abstractmethod
    def connect(self) -> None:
        """Open the vendor links (and cameras) and read the robot's identity; nothing moves."""

    @abc.abstractmethod
    def configure(self) -> None:
        """Put the robot's own settings (limits, gains, payload, watchdogs) in place and read them back."""

    @abc.abstractmethod
    def enable(self) -> None:
        """The explicit (re-)enable: clear the latches, allow motion from the measured pose."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop now and latch (the software e-stop; safe to call from any thread, never waits behind a command)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Undo :meth:`connect` and :meth:`configure` (restore settings, close what was opened); idempotent."""

    @property
    def latched(self) -> str | None:
        """What only :meth:`enable` clears (``"the e-stop"``, a controller error ...), or None."""
        return None

    # ---- measuring and commanding -------------------------------------------------------------------
    @abc.abstractmethod
    def measure(self) -> np.ndarray:
        """The measured state float32 ``[state_dim]`` (what the policy's proprio reads)."""

    @abc.abstractmethod
    def command(self, target) -> np.ndarray:
        """Command the absolute target ``[state_dim]`` through the robot's full safety path (teleop, replay);
        returns the target now commanded."""

    @abc.abstractmethod
    def hold(self) -> bool:
        """Hold the pose (no motion); False when motion is not allowed now."""

    # ---- the task-core surface ----------------------------------------------------------------------
    @abc.abstractmethod
    def reset(self) -> dict:
        """Move to the task's start and return the first observation ``{"state", "image", "variation"}``."""

    @abc.abstractmethod
    def step(self, action) -> tuple[dict, float, bool, bool, dict]:
        """One control period: ``(obs, reward, terminated, truncated, info)`` with ``info["guards"]``."""


@dataclass(frozen=True)
class RobotSpec:
    """A registered robot (:func:`register_robot`).

    Attributes:
        name: what ``robot=`` takes.
        config: its config dataclass (the fields ``+env.<field>=...`` sets), or ``"module:attr"``.
        make: ``make(task, *, dry_run=False, **config_fields) -> TaskEnv``, or ``"module:attr"``.
        devices: the teleop devices that drive it (``recipes.record device=``).
        fake: where its dry run's fakes live.
        retarget: ``retarget(core, **options) -> mapper`` from a device's command to its joint targets (teleop's
            :class:`~tasks.real.teleop.Teleop`), or ``"module:attr"``; None: no teleoperation.
    """

    name: str
    config: Any
    make: Any
    devices: tuple[str, ...] = ()
    fake: str | None = None
    retarget: Any = None

    def resolve(self, what: str):
        """``config``, ``make`` or ``retarget``, imported now if the entry names it as ``"module:attr"``."""
        value = getattr(self, what)
        if isinstance(value, str):
            module, _, attr = value.partition(":")
            value = getattr(importlib.import_module(module), attr)
        return value

    def options(self) -> list[str]:
        """What its env builder takes: the config's fields (``+env.<field>=``) and the builder's own keywords."""
        fields = [f.name for f in dataclasses.fields(self.resolve("config"))]
        own = [p.name for p in inspect.signature(self.resolve("make")).parameters.values()
               if p.kind is p.KEYWORD_ONLY and p.name != "dry_run"]
        return fields + [name for name in own if name not in fields]


_ROBOTS: dict[str, RobotSpec] = {}


def register_robot(name: str, *, config, make, devices=(), fake: str | None = None, retarget=None,
                   replace: bool = False) -> RobotSpec:
    """Name a robot for ``recipes.deploy robot=<name>``, ``recipes.record`` and teleop.

    Args:
        name: the robot's name (its tasks' ``embodiment``).
        config: its config dataclass (or ``"module:attr"``).
        make: its env builder ``make(task, *, dry_run, **fields) -> TaskEnv`` (or ``"module:attr"``).
        devices: the teleop devices that can drive it.
        fake: where the fakes of its vendor surface live.
        retarget: its teleop mapper's factory ``retarget(core, **options)`` (or ``"module:attr"``).
        replace: allow a name already registered (else ``ValueError``).

    Example:
        >>> spec = register_robot("my_arm", config="my_pkg.arm:ArmConfig", make="my_pkg.arm:make_arm_env",
        ...                       devices=("keyboard",), fake="my_pkg.fakes")
        >>> "my_arm" in list_robots()
        True
        >>> unregister_robot("my_arm")
    """
    if name in _ROBOTS and not replace:
        raise ValueError(f"robot {name!r} is already registered ({_ROBOTS[name]}); pass replace=True to replace it")
    spec = RobotSpec(name, config, make, tuple(devices), fake, retarget)
    _ROBOTS[name] = spec
    return spec


def unregister_robot(name: str) -> None:
    """Remove a registered robot (a test's, a plugin's); ``KeyError`` if it is not registered."""
    del _ROBOTS[name]


def list_robots() -> list[str]:
    """The registered robots' names, in registration order."""
    return list(_ROBOTS)


def robot_spec(name: str) -> RobotSpec:
    """The registered robot ``name``; a :class:`UserError` naming the known ones (and the closest) otherwise."""
    if name not in _ROBOTS:
        close = difflib.get_close_matches(str(name), list(_ROBOTS), n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise UserError(f"robot={name!r} is unknown{hint}; the robots are {list(_ROBOTS)} "
                        "(tasks.real.base.register_robot adds one)")
    return _ROBOTS[name]


def make_robot_env(name: str, task: str | None = None, *, dry_run: bool = False, **options):
    """The registered robot's torchrl env for ``task`` (None: the robot's default), on its fakes with ``dry_run=True``.

    ``options`` are its config's fields; one it does not have is a :class:`UserError` naming the fields, before
    anything is connected.
    """
    spec = robot_spec(name)
    unknown = sorted(set(options) - set(spec.options()))
    if unknown:
        raise UserError(f"robot={name} has no option {unknown[0]!r} (env.{unknown[0]}); its options: {spec.options()}")
    return spec.resolve("make")(task, dry_run=dry_run, **options)


def robot_core(env) -> Robot | None:
    """The :class:`Robot` under a torchrl env (``env.core``, through transforms), or None for another env."""
    for candidate in (env, getattr(env, "base_env", None)):
        core = getattr(candidate, "core", None)
        if isinstance(core, Robot):
            return core
    return None


register_robot("xarm7", config="tasks.real.xarm:XArmConfig", make="tasks.real.xarm:make_xarm_env",
               devices=("vive", "keyboard", "spacemouse", "kinesthetic"), fake="tasks.real.fakes.xarm_sdk",
               retarget="tasks.real.teleop:arm_retargeting")
register_robot("allegro", config="tasks.real.allegro:AllegroConfig", make="tasks.real.allegro:make_allegro_env",
               devices=("hand",), fake="tasks.real.fakes.allegro", retarget="tasks.real.teleop:hand_retargeting")
