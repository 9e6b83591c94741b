"""The reach environment: ``gymnasium.make("dqpipe/ReachUR5e-v0", reward="dq" | "euler")``.

It glues the world, arm, gripper, cameras, task and reward; it holds no maths of its own.

Observation (``Dict``), every pose in the robot base frame:
  - ``images`` (not with ``observation="state"``): uint8 ``(6, H, W)``: wrist, front, side cameras ×
    (greyscale, depth), each the [0, 1] value scaled to 0-255 (the policy divides by 255);
  - ``tcp``: float32 ``(9,)``: TCP position (m) and the first two columns of its rotation matrix
    (the continuous 6-D rotation representation: a quaternion's sign flip at w = 0 is exactly
    where a tool pointing down sits);
  - ``target`` (only with ``privileged=True`` or ``observation="state"``): the grasp target in the
    same 9-D form, for an asymmetric critic or a state-based check.
Action: ``Box(-1, 1, (6,))``: a TCP position step in the base frame (× ``max_step_m``) and a
rotation-vector step in the base frame (× ``max_step_rad``), or ``(3,)`` with ``action_space:
position`` (orientation held). The goal is clipped to the workspace box (``workspace_*``,
``min_tcp_height_m``, ``max_tcp_height_m``) and becomes joint references by closed-form IK
(nearest solution to the current joints), tracked by position control for ``physics_substeps``.
A goal that IK cannot reach, or whose solution moves a joint more than ``max_joint_step_rad``
(a branch switch, a swing through a singularity), is refused: the arm holds its references and
``info["ik_failed"]`` is set.

Reward: ``reward`` (the representation, ``dq`` | ``euler``) in form ``reward_form`` (``eq9`` |
``progress``), see :mod:`dqpipe.rewards`.

Episode end: truncated after ``max_steps`` steps, never terminated. Contacts are counted in the
info instead (``table_contact``, ``object_knocked_over``): an early end would forfeit the rest of the
episode's rewards and entropy bonus, and under Eq. 9 it would be an escape. With ``reach_object:
static`` the object is held in place while reaching (the authors' objects weighed 50 kg), and
:meth:`ReachEnv.release_object` gives it back its mass for the grasp.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.spatial.transform import Rotation

from dqpipe import rewards
from dqpipe.config import EnvParams, Params, load_params, params_section
from dqpipe.errors import AssetError, ConfigError
from dqpipe.euler import euler_distance, linear_distance
from dqpipe.oracle import oracle_action
from dqpipe.sim.arm import Arm, pose_matrix
from dqpipe.sim.cameras import CameraRig
from dqpipe.sim.gripper import Gripper
from dqpipe.sim.world import World
from dqpipe.task import EpisodeSpec, grasp_target, load_catalogue, sample_episode, spawn_quat_xyzw, tcp_yaw, tilt_rad

ENV_ID = "dqpipe/ReachUR5e-v0"

# Joint angles the home pose's IK starts from: elbow up, wrist down, the usual UR work pose.
_HOME_SEED_Q = (-np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0)


def pose_features(position, quat_xyzw) -> np.ndarray:
    """9-D pose features: position (m) then the rotation matrix's x and y columns."""
    matrix = Rotation.from_quat(quat_xyzw).as_matrix()
    return np.concatenate([position, matrix[:, 0], matrix[:, 1]]).astype(np.float32)


class ReachEnv(gym.Env):
    """The paper's reach task on the scene built by the ``scene`` stage.

    Args:
        reward: ``dq`` or ``euler``; default: ``params.yaml``'s ``reward``.
        reward_form: ``eq9`` or ``progress``; default: ``params.yaml``'s ``reward_form``.
        object_ids: the objects episodes draw from; default: ``objects.train``.
        params: validated params; default: read from ``params_path``.
        scene_dir: the ``scene`` stage's output (``robot.urdf``, ``robot.json``).
        objects_manifest: the ``convert`` stage's ``objects.json``.
        privileged: add the true target pose to the observation (for an asymmetric critic).
        observation: ``images`` (the cameras and the TCP pose) or ``state`` (the TCP and target poses
            only, no rendering: the state-based check of the learner).
        env_overrides: any :class:`~dqpipe.config.EnvParams` field, e.g. ``max_steps=10``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # 10 Hz control

    def __init__(
        self,
        reward: str | None = None,
        object_ids=None,
        *,
        reward_form: str | None = None,
        params: Params | None = None,
        params_path: str | Path = "params.yaml",
        scene_dir: str | Path = "data/scene",
        objects_manifest: str | Path = "data/ycb/objects.json",
        privileged: bool = False,
        observation: str = "images",
        camera_resolution: int | None = None,
        render_mode: str | None = None,
        **env_overrides,
    ):
        super().__init__()
        params = params if params is not None else load_params(params_path)
        self.params = params
        self.cfg: EnvParams = _override(params.env, env_overrides)
        self.reward_name = reward if reward is not None else params.reward
        self._measure = rewards.error_function(self.reward_name)
        self.reward_form = reward_form if reward_form is not None else params.reward_form
        self._reward = rewards.reward_function(self.reward_form)
        if observation not in ("images", "state"):
            raise ConfigError(f"observation={observation!r} is not valid: use images or state")
        self.observation_mode = observation
        self.object_ids = tuple(object_ids) if object_ids is not None else params.objects.train
        if not self.object_ids:
            raise ConfigError("object_ids is empty: give at least one YCB object id")
        self.catalogue = load_catalogue(Path(objects_manifest), self.object_ids)
        self.privileged = privileged
        self.render_mode = render_mode
        scene = params.scene
        if camera_resolution is not None:
            scene = dataclasses.replace(scene, camera_resolution=camera_resolution)
        self.scene = scene
        self.table_top_base_z_m = scene.table_top_z_m - scene.robot_base_xyz_m[2]  # table top in the base frame

        scene_dir = Path(scene_dir)
        robot_urdf, robot_json = scene_dir / "robot.urdf", scene_dir / "robot.json"
        if not robot_urdf.exists() or not robot_json.exists():
            raise AssetError(f"{robot_urdf} not found: run `dvc repro scene` first")
        layout = json.loads(robot_json.read_text())
        self.world = World.from_scene(scene)
        self.table_id = self.world.add_table()
        # Self-collision off: the hand's fixed parts (palm, coupling, finger bases) overlap by design and
        # their contact forces jam the wrist; the IK never folds the arm onto itself in small steps.
        self.robot_id = self.world.load_robot(robot_urdf, self_collision=False)
        joints = self.world.joint_indices(self.robot_id)
        tcp_link = self.world.link_index(self.robot_id, layout["tcp_link"])
        flange_to_tcp = pose_matrix(layout["flange_to_tcp"]["xyz_m"], layout["flange_to_tcp"]["quat_xyzw"])
        self.arm = Arm(
            self.world,
            self.robot_id,
            [joints[name] for name in layout["arm_joints"]],
            tcp_link,
            flange_to_tcp,
        )
        self.gripper = Gripper.from_robot_json(self.world.client_id, self.robot_id, layout)
        self.cameras = CameraRig.from_scene(
            self.world, scene, self.robot_id, self.world.link_index(self.robot_id, layout["camera_optical_link"])
        )
        self.home_quat_xyzw = (
            Rotation.from_euler("z", self.cfg.home_tcp_yaw_rad) * Rotation.from_euler("x", np.pi)
        ).as_quat()
        home_q = self.arm.inverse(self.cfg.home_tcp_xyz_m, self.home_quat_xyzw, _HOME_SEED_Q)
        if home_q is None:
            raise ConfigError(f"env.home_tcp_xyz_m={list(self.cfg.home_tcp_xyz_m)} is out of the UR5e's reach: move it closer to the base")
        self.home_q = home_q
        self.closing_yaw_offset_rad = self._closing_yaw_offset()

        resolution = scene.camera_resolution
        observation = {"tcp": spaces.Box(-np.inf, np.inf, (9,), np.float32)}
        if observation_mode_images := self.observation_mode == "images":
            observation["images"] = spaces.Box(0, 255, (6, resolution, resolution), np.uint8)
        if privileged or not observation_mode_images:
            observation["target"] = spaces.Box(-np.inf, np.inf, (9,), np.float32)
        self.observation_space = spaces.Dict(observation)
        action_dims = 6 if self.cfg.action_space == "pose" else 3
        self.action_space = spaces.Box(-1.0, 1.0, (action_dims,), np.float32)

        self.object_body: int | None = None
        self.episode: EpisodeSpec | None = None
        self.target_position = np.zeros(3)
        self.target_quat_xyzw = np.array([0.0, 0.0, 0.0, 1.0])
        self.previous_error: rewards.PoseError | None = None
        self.steps = 0

    # ---- Gymnasium API ------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``options={"episode": EpisodeSpec}`` fixes the draw (evaluation)."""
        super().reset(seed=seed)
        spec = (options or {}).get("episode") or sample_episode(
            self.np_random, self.object_ids, self.scene.spawn_center_xy_m, self.scene.spawn_half_extent_m
        )
        if spec.object_id not in self.catalogue:
            raise ConfigError(f"episode object {spec.object_id!r} is not one of this env's objects: {', '.join(self.object_ids)}")
        self.episode = spec
        noise = self.np_random.uniform(-1.0, 1.0, 6) * self.cfg.home_joint_noise_rad
        self.arm.reset_joints(self.home_q + noise)
        self.gripper.reset_open()
        self._place_object(spec)
        self.table_contacts = self.knock_overs = self.ik_failures = 0
        self.last_joint_command = self.arm.joint_positions()
        tcp_position, tcp_quat = self.arm.tcp_pose()
        info = self.catalogue[spec.object_id]
        object_position, object_quat = self.object_pose()
        self.target_position, self.target_quat_xyzw = grasp_target(
            info,
            object_position,
            object_quat,
            self.table_top_base_z_m,
            reference_yaw_rad=tcp_yaw(self.home_quat_xyzw),
            grasp_depth_m=self.cfg.grasp_depth_m,
            closing_yaw_offset_rad=self.closing_yaw_offset_rad,
            min_height_m=self.cfg.min_tcp_height_m,
        )
        self.previous_error = self._measure(tcp_position, tcp_quat, self.target_position, self.target_quat_xyzw)
        self.steps = 0
        return self._observation(tcp_position, tcp_quat), self._info(tcp_position, tcp_quat, self.previous_error)

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        tcp_position, tcp_quat = self.arm.tcp_pose()
        goal_position, goal_quat = self.goal_pose(tcp_position, tcp_quat, action)
        q = self.arm.inverse(goal_position, goal_quat, self.arm.joint_positions(), max_joint_step_rad=self.cfg.max_joint_step_rad)
        ik_failed = q is None
        if not ik_failed:
            self.arm.command_joints(q)
            self.last_joint_command = q
        self.world.step(self.cfg.physics_substeps)
        self.steps += 1

        tcp_position, tcp_quat = self.arm.tcp_pose()
        error = self._measure(tcp_position, tcp_quat, self.target_position, self.target_quat_xyzw)
        reward = self._reward(error, self.previous_error, self.params.reward_params,
                              rotation_controlled=self.cfg.action_space == "pose")
        self.previous_error = error
        table_contact, knocked_over = self._contact_events()
        self.table_contacts += table_contact
        self.knock_overs += knocked_over
        self.ik_failures += ik_failed
        truncated = self.steps >= self.cfg.max_steps
        info = self._info(tcp_position, tcp_quat, error)
        info.update(
            ik_failed=ik_failed, table_contact=table_contact, object_knocked_over=knocked_over,
            goal_position=goal_position if not ik_failed else None,
            episode_events={"table_contacts": self.table_contacts, "knock_overs": self.knock_overs,
                            "ik_failures": self.ik_failures},
        )
        return self._observation(tcp_position, tcp_quat), float(reward), False, truncated, info

    def goal_pose(self, tcp_position, tcp_quat, action) -> tuple[np.ndarray, np.ndarray]:
        """The TCP pose an action in [-1, 1] asks for, clipped to the workspace box (base frame)."""
        low = np.array([*self.cfg.workspace_low_xy_m, self.table_top_base_z_m + self.cfg.min_tcp_height_m])
        high = np.array([*self.cfg.workspace_high_xy_m, self.table_top_base_z_m + self.cfg.max_tcp_height_m])
        goal_position = np.clip(tcp_position + action[:3] * self.cfg.max_step_m, low, high)
        if self.cfg.action_space == "pose":
            goal_quat = (Rotation.from_rotvec(action[3:] * self.cfg.max_step_rad) * Rotation.from_quat(tcp_quat)).as_quat()
        else:
            goal_quat = tcp_quat
        return goal_position, goal_quat

    def release_object(self) -> None:
        """Give a held (``reach_object: static``) object back its real mass, for the grasp."""
        self.world.set_static(self.object_body, False)

    def render(self):
        """An RGB preview: the three cameras' grey and depth images side by side, uint8 (H, 6W, 3)."""
        images = self.cameras.render_all()
        strip = np.concatenate(list(images), axis=1)
        return np.repeat(strip[:, :, None], 3, axis=2)

    def close(self):
        self.world.close()

    # ---- the scripted reference ---------------------------------------------------------------

    def oracle_action(self, goal_position=None, goal_quat_xyzw=None) -> np.ndarray:
        """The scripted controller's action for the current state, towards the true target (or towards
        the given goal pose in the base frame)."""
        tcp_position, tcp_quat = self.arm.tcp_pose()
        return oracle_action(
            tcp_position,
            tcp_quat,
            self.target_position if goal_position is None else goal_position,
            self.target_quat_xyzw if goal_quat_xyzw is None else goal_quat_xyzw,
            max_step_m=self.cfg.max_step_m,
            max_step_rad=self.cfg.max_step_rad,
            action_space=self.cfg.action_space,
        )

    # ---- internals ----------------------------------------------------------------------------

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The object's pose in the robot base frame (position m, quat_xyzw)."""
        return self.world.pose_world_to_base(*self.world.body_pose(self.object_body))

    def _place_object(self, spec: EpisodeSpec) -> None:
        if self.object_body is not None:
            self.world.remove_body(self.object_body)
        info = self.catalogue[spec.object_id]
        position_base = np.array([*spec.position_xy_m, self.table_top_base_z_m + info.com_height_m])
        position_world, quat_world = self.world.pose_base_to_world(position_base, spawn_quat_xyzw(info, spec.yaw_rad))
        self.object_body = self.world.load_object(info.urdf, position_world, quat_world)
        if self.cfg.reach_object == "static":
            self.world.set_static(self.object_body, True)

    def _closing_yaw_offset(self) -> float:
        """Yaw, in the TCP frame, of the gripper's closing direction (from the hand's geometry)."""
        self.arm.reset_joints(self.home_q)
        self.gripper.reset_open()
        _, tcp_quat_world = self.world.link_pose(self.robot_id, self.arm.tcp_link)
        direction = Rotation.from_quat(tcp_quat_world).inv().apply(self.gripper.closing_direction_world())
        return float(np.arctan2(direction[1], direction[0]))

    def _contact_events(self) -> tuple[bool, bool]:
        """(an arm or gripper link touches the table, the object is tilted or fallen off) this step."""
        table_contact = bool(self.world.contacts(self.robot_id, self.table_id))
        position, quat = self.object_pose()
        info = self.catalogue[self.episode.object_id]
        knocked_over = tilt_rad(info, quat) > self.cfg.max_object_tilt_rad or position[2] < self.table_top_base_z_m
        return table_contact, bool(knocked_over)

    def _observation(self, tcp_position, tcp_quat) -> dict:
        observation = {"tcp": pose_features(tcp_position, tcp_quat)}
        if self.observation_mode == "images":
            observation["images"] = self.cameras.render_all()
        if "target" in self.observation_space.spaces:
            observation["target"] = pose_features(self.target_position, self.target_quat_xyzw)
        return observation

    def _info(self, tcp_position, tcp_quat, reward_error: rewards.PoseError) -> dict:
        # The dq rewards already measured this step's dual-quaternion error: reuse it on the hot path.
        if self._measure is rewards.dq_error:
            dq_error = reward_error
        else:
            dq_error = rewards.dq_error(tcp_position, tcp_quat, self.target_position, self.target_quat_xyzw)
        return {
            "object_id": self.episode.object_id,
            "tcp_position": tcp_position,
            "tcp_quaternion_xyzw": tcp_quat,
            "target_position": self.target_position.copy(),
            "target_quaternion_xyzw": self.target_quat_xyzw.copy(),
            "linear_error_m": float(linear_distance(tcp_position, self.target_position)),
            "angle_error_rad": dq_error.theta,
            "euler_error_rad": float(euler_distance(tcp_quat, self.target_quat_xyzw)),
            "dq_theta": dq_error.theta,
            "dq_d": dq_error.d,
        }


def _override(env: EnvParams, overrides: dict) -> EnvParams:
    """EnvParams with keyword overrides, validated like params.yaml."""
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(EnvParams)})
    if unknown:
        raise ConfigError(f"unknown env option {unknown[0]}: valid options are {', '.join(f.name for f in dataclasses.fields(EnvParams))}")
    return params_section(EnvParams, {**dataclasses.asdict(env), **overrides}, "env")
