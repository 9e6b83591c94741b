"""The robot of the scene: UR5e arm, Robotiq 3F gripper and the three cameras, assembled from ``robot.json``.

It owns what the agent's body does: the home pose, turning an action into joint references (the
action semantics) and observing (the TCP pose, the images). Frames: the robot base frame (see
:mod:`dqpipe.sim.arm`); positions in metres, quaternions (x, y, z, w), angles in radians.

An action is ``(6,)`` in [-1, 1] (``action_space: pose``): a TCP position step in the base frame
(× ``max_step_m``) and a rotation-vector step in the base frame (× ``max_step_rad``); or ``(3,)``
(``position``: the orientation is held). The goal is clipped to the workspace box and becomes joint
references by closed-form IK (nearest solution to the current joints), tracked by position control
for ``physics_substeps`` physics steps. A goal IK cannot reach, or whose solution moves any joint more
than ``max_joint_step_rad``, is refused: the arm holds its references.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from dqpipe.config import EnvParams
from dqpipe.errors import AssetError, ConfigError
from dqpipe.sim.arm import Arm, pose_matrix
from dqpipe.sim.cameras import CameraRig
from dqpipe.sim.gripper import Gripper
from dqpipe.sim.world import World

# Joint angles the home pose's IK starts from: elbow up, wrist down, the usual UR work pose.
_HOME_SEED_Q = (-np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0)


class Robot:
    """The UR5e + Robotiq 3F + wrist camera (and the two fixed cameras) in a :class:`World`.

    Args:
        world: the World to load into (its table must already be there, for the contact checks).
        scene_dir: the ``scene`` stage's output (``robot.urdf``, ``robot.json``).
        scene: :class:`~dqpipe.config.SceneParams` (cameras).
        cfg: :class:`~dqpipe.config.EnvParams` (home pose, action scaling, guards, workspace).
    """

    def __init__(self, world: World, scene_dir: str | Path, scene, cfg: EnvParams):
        scene_dir = Path(scene_dir)
        robot_urdf, robot_json = scene_dir / "robot.urdf", scene_dir / "robot.json"
        if not robot_urdf.exists() or not robot_json.exists():
            raise AssetError(f"{robot_urdf} not found: run `dvc repro scene` first")
        layout = json.loads(robot_json.read_text())
        self.world, self.cfg = world, cfg
        self.table_top_base_z_m = scene.table_top_z_m - scene.robot_base_xyz_m[2]
        # Self-collision off: the hand's fixed parts (palm, coupling, finger bases) overlap by design and
        # their contact forces jam the wrist; the IK never folds the arm onto itself in small steps.
        self.body = world.load_robot(robot_urdf, self_collision=False)
        joints = world.joint_indices(self.body)
        flange_to_tcp = pose_matrix(layout["flange_to_tcp"]["xyz_m"], layout["flange_to_tcp"]["quat_xyzw"])
        self.arm = Arm(world, self.body, [joints[name] for name in layout["arm_joints"]],
                       world.link_index(self.body, layout["tcp_link"]), flange_to_tcp)
        self.gripper = Gripper.from_robot_json(world, self.body, layout, pad_friction=scene.finger_pad_friction)
        self.cameras = CameraRig.from_scene(world, scene, self.body, world.link_index(self.body, layout["camera_optical_link"]))
        self.home_quat_xyzw = (Rotation.from_euler("z", cfg.home_tcp_yaw_rad) * Rotation.from_euler("x", np.pi)).as_quat()
        home_q = self.arm.inverse(cfg.home_tcp_xyz_m, self.home_quat_xyzw, _HOME_SEED_Q)
        if home_q is None:
            raise ConfigError(f"env.home_tcp_xyz_m={list(cfg.home_tcp_xyz_m)} is out of the UR5e's reach: move it closer to the base")
        self.home_q = home_q
        self.closing_yaw_offset_rad = self._closing_yaw_offset()
        self.last_joint_command = self.arm.joint_positions()
        self.action_dims = 6 if cfg.action_space == "pose" else 3

    def reset(self, rng: np.random.Generator) -> None:
        """Home pose plus uniform joint noise of ``home_joint_noise_rad`` (drawn from ``rng``), gripper open."""
        noise = rng.uniform(-1.0, 1.0, 6) * self.cfg.home_joint_noise_rad
        self.arm.reset_joints(self.home_q + noise)
        self.gripper.reset_open()
        self.last_joint_command = self.arm.joint_positions()

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The TCP pose in the base frame: (position m, quat_xyzw)."""
        return self.arm.tcp_pose()

    def goal_pose(self, tcp_position, tcp_quat, action) -> tuple[np.ndarray, np.ndarray]:
        """The TCP pose an action in [-1, 1] asks for, clipped to the workspace box (base frame)."""
        cfg = self.cfg
        low = np.array([*cfg.workspace_low_xy_m, self.table_top_base_z_m + cfg.min_tcp_height_m])
        high = np.array([*cfg.workspace_high_xy_m, self.table_top_base_z_m + cfg.max_tcp_height_m])
        goal_position = np.clip(tcp_position + action[:3] * cfg.max_step_m, low, high)
        if cfg.action_space == "pose":
            goal_quat = (Rotation.from_rotvec(action[3:] * cfg.max_step_rad) * Rotation.from_quat(tcp_quat)).as_quat()
        else:
            goal_quat = tcp_quat
        return goal_position, goal_quat

    def apply_action(self, action) -> np.ndarray | None:
        """Command the action's goal and step the physics for one control period.

        Returns the commanded goal position (base frame, m), or None where IK refused the step.
        """
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        goal_position, goal_quat = self.goal_pose(*self.tcp_pose(), action)
        q = self.arm.inverse(goal_position, goal_quat, self.arm.joint_positions(), max_joint_step_rad=self.cfg.max_joint_step_rad)
        if q is not None:
            self.arm.command_joints(q)
            self.last_joint_command = q
        self.world.step(self.cfg.physics_substeps)
        return goal_position if q is not None else None

    def images(self) -> np.ndarray:
        """uint8 (6, H, W): wrist, front, side × (grey, depth)."""
        return self.cameras.render_all()

    def touches(self, body_id: int) -> bool:
        """Whether any arm or gripper link touches ``body_id`` (valid after a physics step)."""
        return bool(self.world.contacts(self.body, body_id))

    def _closing_yaw_offset(self) -> float:
        """Yaw, in the TCP frame, of the gripper's closing direction (from the hand's geometry)."""
        self.arm.reset_joints(self.home_q)
        self.gripper.reset_open()
        _, tcp_quat_world = self.world.link_pose(self.body, self.arm.tcp_link)
        direction = Rotation.from_quat(tcp_quat_world).inv().apply(self.gripper.closing_direction_world())
        return float(np.arctan2(direction[1], direction[0]))
