"""The simulation core shared by every task and by both env adapters (torchrl and gymnasium).

A task is one subclass of :class:`ArmTask` that adds its objects to the table-top scene, places
them for random resets and for the fixed variations of both splits (16 ``"test"`` variations,
only ever reported, and 9 ``"val"`` ones off the test grid, where defaults are chosen; see
:func:`grid_point` and :func:`val_point`), and says when the episode succeeded.
Everything else lives here once: the xArm7 scene (``tasks/robots``), the 5 Hz delta-joint control
through :class:`tasks.safety.SafetyLayer`, the PD servos' physics sub-steps, robot initial-pose
randomisation, object placement and parking, and rendering through
:class:`tasks.sim.render.CameraRenderer`. No torch here.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from mvp_tr.core.keys import NUM_VAL_VARIATIONS, NUM_VARIATIONS, RANDOM_VARIATION, SPLITS, variation_id
from tasks.sim.config import SimConfig
from tasks.sim.render import CameraRenderer

__all__ = ["Variations", "TaskCore", "grid_point", "val_point", "check_variation", "ARM_JOINTS", "PARKED_GROUP"]

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
PARKED_GROUP = 5  # geom group of parked bodies (ArmTask.park_body): not drawn by MuJoCo's default scene option


def check_variation(k, num_variations: int, split: str = "test") -> int | None:
    """``k`` as an int in [0, num_variations), or None; anything else raises ``ValueError``."""
    if k is not None and (isinstance(k, bool) or not isinstance(k, (int, np.integer))
                          or not 0 <= int(k) < num_variations):
        raise ValueError(f"{split} variation {k!r} is out of range; use an int in [0, {num_variations}) or None")
    return None if k is None else int(k)


def grid_point(k: int, low, high, n: int = 4) -> np.ndarray:
    """Centre of cell ``k`` of an ``n x n`` grid over the box ``[low, high]`` (row-major, x first).

    Example:
        >>> grid_point(0, (0.0, 0.0), (0.4, 0.4))
        array([0.05, 0.05])
    """
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    ix, iy = k // n, k % n
    return low + (np.array([ix, iy]) + 0.5) * (high - low) / n


def val_point(j: int, low, high, n: int = 4) -> np.ndarray:
    """Validation point ``j``: interior corner ``j`` of the ``n x n`` grid of :func:`grid_point`.

    The ``(n - 1)^2`` corners where four cells meet (row-major, x first) lie half a cell from every
    test point along both axes, inside the same box: never on the test grid.

    Example:
        >>> val_point(0, (0.0, 0.0), (0.4, 0.4))
        array([0.1, 0.1])
    """
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    ix, iy = j // (n - 1), j % (n - 1)
    return low + (np.array([ix, iy]) + 1.0) * (high - low) / n


class Variations:
    """The fixed-variation and seeding surface every task core shares (simulated here or external):
    ``num_variations`` test and ``num_val_variations`` validation variations, ``self.rng`` for the
    random training resets."""

    num_variations: int = NUM_VARIATIONS
    num_val_variations: int = NUM_VAL_VARIATIONS
    embodiment: str | None = None  # the robot ("xarm7", "allegro", ...); a deployed policy is checked against it
    #: the task this one is a harder variant of (``close_fridge`` for ``close_fridge_wide``); None: a task of its own
    variant_of: str | None = None
    #: names of the entries of :meth:`privileged_state` (what the task's expert reads: object and goal
    #: poses, the door angle ...); ``()``: the task declares none (a real robot, a plain gymnasium env)
    privileged_names: tuple[str, ...] = ()

    def privileged_state(self) -> np.ndarray | None:
        """The low-dimensional privileged state ``[len(privileged_names)]`` float32 of the current
        step (``("observation", "privileged")``; the ``oracle_state`` contender's input), or None."""
        return None

    def seed(self, seed: int | None) -> None:
        """Reseed the random training resets."""
        self.rng = np.random.default_rng(seed)

    def set_variation(self, k: int | None, split: str = "test") -> None:
        """Fix the next resets to variation ``k`` of ``split``, or ``None`` for random resets.

        Args:
            k: test variation in [0, num_variations), val variation in [0, num_val_variations), or None.
            split: ``"test"`` (reported) or ``"val"`` (where defaults are chosen).
        """
        if split not in SPLITS:
            raise ValueError(f"split={split!r} is unknown; use one of {SPLITS}")
        n = self.num_variations if split == "test" else self.num_val_variations
        self.variation = check_variation(k, n, split)
        self.split = split


class TaskCore(Variations):
    """Base class of every simulated task, whatever the embodiment (the simulator core, no torch).

    It holds what every task shares: the config, the safety layer every action goes through, the
    compiled MuJoCo model, the fixed variations of both splits, the 5 Hz control step (physics
    sub-steps, success, truncation), rendering and the free-body helpers. An embodiment's base
    (:class:`ArmTask` for the xArm7, :class:`tasks.sim.hand.HandTask` for the Allegro hand)
    implements the robot hooks (:meth:`build_spec`, :meth:`make_safety`, :meth:`bind_robot`,
    :meth:`initial_target`, :meth:`set_robot`, :meth:`apply_ctrl`, :meth:`joint_state`); each task
    implements :meth:`add_objects`, :meth:`place_objects` and :meth:`is_success`.

    Fixed variations come in two splits (``set_variation(k, split=...)``): ``"test"``, k in
    [0, num_variations), the reported evaluation variations; ``"val"``, k in [0, 9), fixed
    positions off the test grid where defaults and hyper-parameters are chosen. Both start the
    robot at its centre pose and are stateless (the same k gives the same scene whatever ran
    before). The ``"variation"`` observation is the id of :func:`mvp_tr.core.keys.variation_id`
    (val k -> 16 + k).
    """

    name: str = "task"
    config_class: type = SimConfig
    default_max_steps: int = 50
    expert_class: type | None = None
    state_dim: int = 8
    action_dim: int = 8
    #: hidden sizes of the BC controller MLP the paper uses for this task (recipes read it)
    controller_hidden: tuple[int, ...] = (256, 128, 64)
    #: held-out evaluation conditions besides the task's own (``recipes.compare`` runs every model on
    #: each and reports them apart): name -> the env options of each block of the protocol's variations
    #: (AllegroReach: ``"unseen"``, three blocks of 16 variations over its 45 unseen objects)
    eval_sets: dict[str, tuple[dict, ...]] = {}

    def __init__(self, config: SimConfig | None = None, seed: int | None = None):
        self.config = config or self.config_class()
        self.max_steps = self.config.max_steps or self.default_max_steps
        self.safety = self.make_safety()
        spec = self.build_spec()
        self.add_objects(spec)
        self.model = self.compile_spec(spec)
        self.model.opt.timestep = self.config.timestep
        self.data = mujoco.MjData(self.model)
        self.bind_robot()
        self.rng = np.random.default_rng(seed)
        self.variation: int | None = None  # index within self.split, None = random resets
        self.split = "test"
        self.current_variation = RANDOM_VARIATION
        self.target = self.initial_target(None)  # [action_dim] absolute targets
        self.steps = 0
        self._renderer: CameraRenderer | None = None
        self._parked: dict[int, tuple] = {}  # body id -> its own collision, group and gravcomp settings

    # ---- to implement by each robot base ---------------------------------------------------------
    @classmethod
    def menagerie_xml(cls, path=None):
        """The robot's MJCF in a local MuJoCo Menagerie copy (``robot="menagerie"``); ``ValueError``
        naming where it was looked for when it is not there."""
        raise ValueError(f"task {cls.name!r} has no MuJoCo Menagerie robot")

    def make_safety(self):
        """The :class:`tasks.safety.JointSafetyLayer` of this robot, from ``self.config``."""
        raise NotImplementedError

    def build_spec(self) -> mujoco.MjSpec:
        """The robot's scene as an ``MjSpec`` (objects are added to it next)."""
        raise NotImplementedError

    def compile_spec(self, spec: mujoco.MjSpec) -> mujoco.MjModel:
        return spec.compile()

    def bind_robot(self) -> None:
        """Look up the robot's joint / site / body ids in the compiled ``self.model``."""
        raise NotImplementedError

    def initial_target(self, rng) -> np.ndarray:
        """The absolute target ``[action_dim]`` to reset to: the centre pose, plus noise from ``rng``
        (a random training reset) unless ``rng`` is None (a fixed variation), clipped into the safety bounds."""
        raise NotImplementedError

    def set_robot(self, target: np.ndarray) -> None:
        """Put the robot's joints at the absolute target ``target`` (a reset)."""
        raise NotImplementedError

    def apply_ctrl(self) -> None:
        """Write ``self.target`` to the actuators."""
        raise NotImplementedError

    def joint_state(self) -> np.ndarray:
        """Proprio ``[state_dim]`` float32."""
        raise NotImplementedError

    # ---- to implement by each task -------------------------------------------------------------
    def add_objects(self, spec: mujoco.MjSpec) -> None:
        """Add the task's bodies to the scene spec (``spec.worldbody.add_body(...)``)."""
        raise NotImplementedError

    def place_objects(self, variation: int | None, split: str = "test") -> None:
        """Set the objects' poses in ``self.data`` for variation k of ``split`` (``"test"``: the 4 x 4
        grid; ``"val"``: off it, deterministically), or at random (``self.rng``) for None."""
        raise NotImplementedError

    def is_success(self) -> bool:
        """Whether the current state satisfies the task's success criterion."""
        raise NotImplementedError

    # ---- shared machinery ----------------------------------------------------------------------
    def reset(self) -> dict:
        """Reset robot and objects (variation or random) and return the first observation."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        target = self.initial_target(self.rng if self.variation is None else None)
        self.set_robot(target)
        self.place_objects(self.variation, split=self.split)
        self.target = target
        self.apply_ctrl()
        mujoco.mj_forward(m, d)
        self.steps = 0
        self.current_variation = (RANDOM_VARIATION if self.variation is None
                                  else variation_id(self.variation, self.split))
        self.safety.reset()
        return self.observation()

    def step(self, action) -> tuple[dict, float, bool, bool, dict]:
        """Apply one control step (``control_dt``, 200 ms) of a delta action through the safety layer.

        Returns:
            ``(obs, reward, terminated, truncated, info)``; ``info`` has ``success`` and ``safety_violation``.
        """
        self.target, report = self.safety.apply(action, self.target)
        self.apply_ctrl()
        m, d = self.model, self.data
        bad_before = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        mujoco.mj_step(m, d, nstep=self.config.substeps)
        # body/site/camera poses of the final qpos for success and rendering (a full mj_forward
        # would also redo collision and dynamics: ~6x the cost)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number != bad_before:
            raise RuntimeError(f"{self.name}: MuJoCo became unstable (bad qacc) at step {self.steps}; "
                               "lower timestep or the PD gains")
        self.steps += 1
        success = bool(self.is_success())
        terminated = success
        truncated = (not terminated) and self.steps >= self.max_steps
        info = {"success": success, "safety_violation": self.safety.episode_flagged, "safety": report}
        return self.observation(), float(success), terminated, truncated, info

    # ---- observation -----------------------------------------------------------------------------
    def observation(self) -> dict:
        obs = {"image": self.render(), "state": self.joint_state(), "variation": self.current_variation}
        if self.privileged_names:
            obs["privileged"] = np.asarray(self.privileged_state(), dtype=np.float32)
        return obs

    @property
    def renderer(self) -> CameraRenderer:
        """The task's :class:`~tasks.sim.render.CameraRenderer` (made on first use)."""
        if self._renderer is None:
            self._renderer = CameraRenderer(self.model, self.config.cameras, self.config.image_size,
                                            self.config.render_quality)
        return self._renderer

    def render(self) -> dict[str, np.ndarray]:
        """Render every requested camera: ``{camera: uint8 [H, W, 3]}``."""
        return self.renderer.render(self.data)

    def close(self) -> None:
        """Release the renderer's GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- helpers for tasks -----------------------------------------------------------------------
    @staticmethod
    def add_free_box(spec: mujoco.MjSpec, name: str, half: float, *, mass: float, rgba, friction,
                     **geom) -> None:
        """Add a free-joint cube of half size ``half`` (m) resting on the table, colliding with the
        robot and the scene (``contype=1, conaffinity=3``); extra ``geom`` fields (solref ...) pass through."""
        body = spec.worldbody.add_body(name=name, pos=[0.45, 0.0, half])
        body.add_freejoint(name=name)
        body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=[half] * 3, mass=mass, rgba=rgba,
                      contype=1, conaffinity=3, friction=friction, **geom)

    def set_free_body(self, body: str, pos, yaw: float = 0.0) -> None:
        """Place a free-joint body at ``pos`` [3] with rotation ``yaw`` (rad) about world z, at rest
        (a parked body, :meth:`park_body`, is brought back into play first)."""
        m = self.model
        b = m.body(body).id
        if b in self._parked:
            geoms = self._geoms(b)
            m.geom_contype[geoms], m.geom_conaffinity[geoms], m.geom_group[geoms], body_flags = self._parked.pop(b)
            m.body_contype[b], m.body_conaffinity[b], m.body_gravcomp[b] = body_flags
        self._place(b, pos, yaw)

    def park_body(self, body: str, pos) -> None:
        """Take a free-joint body out of play at ``pos`` [3]: at rest, gravity-compensated, without
        contacts and not drawn (its geoms move to group :data:`PARKED_GROUP`).

        Objects a task does not use in an episode (PickFruit's other seven fruits, PickSink's unused
        clutter) wait like this under the table: resting on the floor they cost ~20 contacts per
        physics sub-step and, though out of view, their share of every render. The robot's own
        gravcomp bodies make MuJoCo apply ``body_gravcomp`` at run time. :meth:`set_free_body`
        restores the body's contacts, group and gravcomp.
        """
        m = self.model
        if not m.ngravcomp:  # MuJoCo skips body_gravcomp unless some body had it at compile time
            raise RuntimeError(f"park_body({body!r}): the scene has no gravcomp body, so a parked body would fall")
        b = m.body(body).id
        if b not in self._parked:  # a body parked already keeps its saved settings and is only moved
            geoms = self._geoms(b)
            self._parked[b] = (m.geom_contype[geoms].copy(), m.geom_conaffinity[geoms].copy(),
                               m.geom_group[geoms].copy(), (m.body_contype[b], m.body_conaffinity[b], m.body_gravcomp[b]))
            m.geom_contype[geoms] = m.geom_conaffinity[geoms] = 0
            m.body_contype[b] = m.body_conaffinity[b] = 0
            m.geom_group[geoms] = PARKED_GROUP
            m.body_gravcomp[b] = 1.0
        self._place(b, pos, 0.0)

    def _geoms(self, b: int) -> slice:
        """The geoms of body ``b`` (contiguous in a compiled model)."""
        return slice(self.model.body_geomadr[b], self.model.body_geomadr[b] + self.model.body_geomnum[b])

    def _place(self, b: int, pos, yaw: float) -> None:
        """Free-joint pose of body ``b`` at ``pos`` with ``yaw`` about world z, velocity zero."""
        m, d = self.model, self.data
        jnt = m.body_jntadr[b]
        adr, dof = m.jnt_qposadr[jnt], m.jnt_dofadr[jnt]
        d.qpos[adr:adr + 3] = pos
        d.qpos[adr + 3:adr + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        d.qvel[dof:dof + 6] = 0.0

