"""The xArm7's task base: :class:`ArmTask` (the arm's hooks of :class:`tasks.sim.core.TaskCore`).

``tasks.sim.arm.ArmTask`` and ``tasks.sim.ArmTask`` stay valid imports.
"""

from __future__ import annotations

import mujoco
import numpy as np

from tasks.robots import HOME, build_scene, empty_prefix_quiet, find_menagerie_xml
from tasks.safety import SafetyLayer
from tasks.sim.config import ArmConfig
from tasks.sim.core import ARM_JOINTS, TaskCore
from tasks.sim.grasp import add_grip_pairs

__all__ = ["ArmTask"]


class ArmTask(TaskCore):
    """Base class of a table-top xArm7 task: the xArm7 scene (``tasks/robots``), 5 Hz delta-joint
    control of 7 joints + the gripper through :class:`tasks.safety.SafetyLayer`, robot initial-pose
    randomisation around the home pose.

    Subclasses set ``name`` (done by ``register_task``), ``default_max_steps``, ``expert_class`` and
    implement :meth:`add_objects`, :meth:`place_objects` and :meth:`is_success`.

    Args:
        config: a :class:`ArmConfig`.
        seed: seed of the random resets (``None``: fresh entropy).

    Example:
        >>> from tasks import make_sim
        >>> core = make_sim("reach_block")
        >>> obs = core.reset()
        >>> obs["state"].shape, obs["image"]["wrist"].shape
        ((8,), (224, 224, 3))
    """

    config_class = ArmConfig
    embodiment = "xarm7"  # the robot a policy of this task drives (checked by mvp_tr.deploy.policies)
    state_dim = 8
    action_dim = 8

    @classmethod
    def menagerie_xml(cls, path=None):
        return find_menagerie_xml(path)

    def make_safety(self) -> SafetyLayer:
        return SafetyLayer(max_delta=self.config.max_delta, gripper_max_delta=self.config.gripper_max_delta,
                           margin=self.config.joint_margin, table=self.config.joint_table)

    def build_spec(self) -> mujoco.MjSpec:
        spec, self.robot = build_scene(self.config.robot, self.config.menagerie_path)
        return spec

    def compile_spec(self, spec: mujoco.MjSpec) -> mujoco.MjModel:
        add_grip_pairs(spec)
        with empty_prefix_quiet():  # a Menagerie robot is attached with an empty name prefix
            return spec.compile()

    def bind_robot(self) -> None:
        m = self.model
        self.arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self.arm_dofs = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self.finger_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in self.robot.gripper_joints])
        self.tcp_site = m.site("tcp").id
        self.finger_bodies = (m.body("left_finger").id, m.body("right_finger").id)  # for fingers_touch

    def centre_pose(self) -> np.ndarray:
        """Robot joint positions ``[7]`` at the centre of the initial-pose randomisation (home)."""
        return HOME.copy()

    def initial_target(self, rng) -> np.ndarray:
        q = self.centre_pose()
        if rng is not None:
            q = q + rng.uniform(-self.config.robot_noise, self.config.robot_noise, size=7)
        return self.safety.clip_target(np.append(q, 0.0))  # gripper open

    def set_robot(self, target: np.ndarray) -> None:
        self.data.qpos[self.arm_qpos] = target[:7]
        self.data.qpos[self.finger_qpos] = 0.0

    def apply_ctrl(self) -> None:
        self.data.ctrl[:7] = self.target[:7]
        self.data.ctrl[7] = self.target[7] * self.robot.gripper_ctrl

    def joint_state(self) -> np.ndarray:
        """Proprio ``[8]`` float32: 7 joint positions (rad) + gripper (0 open .. 1 closed)."""
        qpos = self.data.qpos
        state = np.empty(8, dtype=np.float32)  # [8]
        state[:7] = qpos[self.arm_qpos]
        state[7] = min(max(qpos[self.finger_qpos[0]] / self.robot.gripper_travel, 0.0), 1.0)
        return state

    def tcp_pos(self) -> np.ndarray:
        """World position ``[3]`` of the gripper's TCP site."""
        return self.data.site_xpos[self.tcp_site].copy()
