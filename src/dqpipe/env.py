"""The reach environment: ``gymnasium.make("dqpipe/ReachUR5e-v0", reward="dq" | "euler")``.

A junction, as panda-gym's ``RobotTaskEnv``: it composes the :class:`~dqpipe.sim.world.World`, the
:class:`~dqpipe.sim.robot.Robot` (home pose, action semantics, observing) and the
:class:`~dqpipe.task.ReachTask` (episode, target, reward, events); it holds no maths of its own.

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
info instead (``table_contact``, ``object_contact``, ``object_knocked_over``): an early end would forfeit the rest of the
episode's rewards and entropy bonus, and under Eq. 9 it would be an escape. With ``reach_object:
static`` the object is held in place while reaching (the authors' objects weighed 50 kg), and
:meth:`ReachTask.release_object` gives it back its mass for the grasp; nothing can knock it over then, so
``object_knocked_over`` (and the episode tables' ``knock_overs``) is always 0 (False) under ``static``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.spatial.transform import Rotation

from dqpipe import rewards
from dqpipe.config import EnvParams, Params, load_params, params_section
from dqpipe.errors import ConfigError
from dqpipe.euler import euler_distance, linear_distance
from dqpipe.oracle import oracle_action
from dqpipe.sim.robot import Robot
from dqpipe.sim.world import World
from dqpipe.task import ReachTask, load_catalogue, sample_episode, tcp_yaw

ENV_ID = "dqpipe/ReachUR5e-v0"
OBSERVATIONS = ("images", "state")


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
        privileged: add the true target pose to the observation (for an asymmetric critic, the aux head).
        observation: ``images`` (the cameras and the TCP pose) or ``state`` (the TCP and target poses
            only, no rendering: the state-based check of the learner).
        env_overrides: any :class:`~dqpipe.config.EnvParams` field, e.g. ``max_steps=10``.

    Relative paths resolve against the working directory and then the project root, so the env also works
    from outside the checkout's root.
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
        params = params if params is not None else load_params(project_path(params_path))
        self.params = params
        self.cfg: EnvParams = _override(params.env, env_overrides)
        self.reward_name = reward if reward is not None else params.reward
        measure = rewards.error_function(self.reward_name)
        self.reward_form = reward_form if reward_form is not None else params.reward_form
        reward_fn = rewards.reward_function(self.reward_form)
        if observation not in OBSERVATIONS:
            raise ConfigError(f"observation={observation!r} is not valid: use one of {', '.join(OBSERVATIONS)}")
        self.observation_mode = observation
        self.object_ids = tuple(object_ids) if object_ids is not None else params.objects.train
        if not self.object_ids:
            raise ConfigError("object_ids is empty: give at least one YCB object id")
        self.catalogue = load_catalogue(project_path(objects_manifest), self.object_ids)
        self.privileged = privileged
        self.render_mode = render_mode
        scene = params.scene
        if camera_resolution is not None:
            scene = dataclasses.replace(scene, camera_resolution=camera_resolution)
        self.scene = scene

        self._scene_dir = project_path(scene_dir)
        self._measure, self._reward_fn = measure, reward_fn
        self._build_world()

        resolution = scene.camera_resolution
        spaces_ = {"tcp": spaces.Box(-np.inf, np.inf, (9,), np.float32)}
        if observation == "images":
            spaces_["images"] = spaces.Box(0, 255, (6, resolution, resolution), np.uint8)
        if privileged or observation == "state":
            spaces_["target"] = spaces.Box(-np.inf, np.inf, (9,), np.float32)
        self.observation_space = spaces.Dict(spaces_)
        self.action_space = spaces.Box(-1.0, 1.0, (self.robot.action_dims,), np.float32)

    def _build_world(self) -> None:
        """A new PyBullet world with the table and the robot, and the task on it."""
        self.world = World.from_scene(self.scene)
        self.table_id = self.world.add_table()
        self.robot = Robot(self.world, self._scene_dir, self.scene, self.cfg)
        self.world.add_ground()  # after the table and the robot, which keep the body ids they had without it
        self.task = ReachTask(
            self.world, self.catalogue, self.cfg, self.params.reward_params, measure=self._measure,
            reward_fn=self._reward_fn, table_top_base_z_m=self.robot.table_top_base_z_m,
            reference_yaw_rad=tcp_yaw(self.robot.home_quat_xyzw), closing_yaw_offset_rad=self.robot.closing_yaw_offset_rad,
        )

    # ---- Gymnasium API ------------------------------------------------------------------------

    episode_draw_state: dict | None = None
    """The state of ``np_random`` this episode's draws (the spec, then the home-joint noise) started from; None
    for an episode given by ``options``. Passed back as ``options={"draw_state": ...}``, it starts the same
    episode again: a resumed training run continues the episode sequence of the run it resumes."""

    episode_actions: list[np.ndarray]
    """The actions this episode has been stepped with so far (copies, in order): with
    ``episode_draw_state`` they rebuild the episode's state in a fresh env (a resume continues mid-episode)."""

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``options={"episode": EpisodeSpec}`` fixes the draw (evaluation);
        ``options={"draw_state": state}`` sets ``np_random`` to ``state`` (see ``episode_draw_state``) first.

        An episode starts in a world that has never stepped: after one that did, the reset builds a new world,
        because PyBullet keeps solver state across a reset that no body state shows, and an episode would depend on
        the episodes before it. So an episode is a function of its draws and actions alone, in a long-lived env
        (training) as in a fresh one (a resume's replay). A reset that follows one never stepped (the posed scenes'
        renders) keeps the world."""
        super().reset(seed=seed)
        if self.world.steps_taken:
            self.world.close()
            self._build_world()
        options = options or {}
        if options.get("draw_state") is not None:
            self.np_random.bit_generator.state = options["draw_state"]
        spec = options.get("episode")
        self.episode_draw_state = None
        self.episode_actions = []
        if spec is None:
            self.episode_draw_state = self.np_random.bit_generator.state
            spec = sample_episode(self.np_random, self.object_ids, self.scene.spawn_center_xy_m,
                                  self.scene.spawn_half_extent_m)
        if spec.object_id not in self.catalogue:
            raise ConfigError(f"episode object {spec.object_id!r} is not one of this env's objects: {', '.join(self.object_ids)}")
        self.robot.reset(self.np_random)
        tcp_position, tcp_quat = self.robot.tcp_pose()
        error = self.task.reset(spec, tcp_position, tcp_quat)
        return self._observation(tcp_position, tcp_quat), self._info(tcp_position, tcp_quat, error)

    def step(self, action):
        self.episode_actions.append(np.array(action))  # a copy: the caller may reuse its array
        goal_position = self.robot.apply_action(action)
        tcp_position, tcp_quat = self.robot.tcp_pose()
        table_contact = self.robot.touches(self.table_id)
        object_contact = self.robot.touches(self.task.object_body)
        reward, error, knocked_over, truncated = self.task.step(
            tcp_position, tcp_quat, table_contact=table_contact, ik_failed=goal_position is None,
            object_contact=object_contact)
        info = self._info(tcp_position, tcp_quat, error)
        info.update(ik_failed=goal_position is None, table_contact=table_contact, object_contact=object_contact,
                    object_knocked_over=knocked_over, goal_position=goal_position, episode_events=dict(self.task.events))
        return self._observation(tcp_position, tcp_quat), reward, False, truncated, info

    def render(self):
        """An RGB preview: the three cameras' grey and depth images side by side, uint8 (H, 6W, 3)."""
        strip = np.concatenate(list(self.robot.images()), axis=1)
        return np.repeat(strip[:, :, None], 3, axis=2)

    def close(self):
        self.world.close()

    # ---- the scripted reference ---------------------------------------------------------------

    def oracle_action(self, goal_position=None, goal_quat_xyzw=None) -> np.ndarray:
        """The scripted controller's action for the current state, towards the true target (or towards
        the given goal pose in the base frame)."""
        tcp_position, tcp_quat = self.robot.tcp_pose()
        return oracle_action(
            tcp_position,
            tcp_quat,
            self.task.target_position if goal_position is None else goal_position,
            self.task.target_quat_xyzw if goal_quat_xyzw is None else goal_quat_xyzw,
            max_step_m=self.cfg.max_step_m,
            max_step_rad=self.cfg.max_step_rad,
            action_space=self.cfg.action_space,
        )

    # ---- views of the parts (read-only conveniences) ------------------------------------------

    @property
    def arm(self):
        return self.robot.arm

    @property
    def target_position(self) -> np.ndarray:
        return self.task.target_position

    @property
    def target_quat_xyzw(self) -> np.ndarray:
        return self.task.target_quat_xyzw

    @property
    def home_target_quat_xyzw(self) -> np.ndarray:
        """The target's orientation under ``env.symmetric_target: home`` (fixed for the episode)."""
        return self.task.home_target_quat_xyzw

    @property
    def object_body(self) -> int | None:
        return self.task.object_body

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The object's pose in the robot base frame (position m, quat_xyzw)."""
        return self.task.object_pose()

    # ---- internals ----------------------------------------------------------------------------

    def _observation(self, tcp_position, tcp_quat) -> dict:
        observation = {"tcp": pose_features(tcp_position, tcp_quat)}
        if self.observation_mode == "images":
            observation["images"] = self.robot.images()
        if "target" in self.observation_space.spaces:
            observation["target"] = pose_features(self.task.target_position, self.task.target_quat_xyzw)
        return observation

    def _info(self, tcp_position, tcp_quat, reward_error: rewards.PoseError) -> dict:
        target_position, target_quat = self.task.target_position, self.task.target_quat_xyzw
        # The dq rewards already measured this step's dual-quaternion error: reuse it on the hot path.
        if self.task.measure is rewards.dq_error:
            dq_error = reward_error
        else:
            dq_error = rewards.dq_error(tcp_position, tcp_quat, target_position, target_quat)
        return {
            "object_id": self.task.episode.object_id,
            "tcp_position": tcp_position,
            "tcp_quaternion_xyzw": tcp_quat,
            "target_position": target_position.copy(),
            "target_quaternion_xyzw": target_quat.copy(),
            "linear_error_m": float(linear_distance(tcp_position, target_position)),
            "angle_error_rad": dq_error.theta,
            "euler_error_rad": float(euler_distance(tcp_quat, target_quat)),
            "dq_theta": dq_error.theta,
            "dq_d": dq_error.d,
        }


def project_path(path: str | Path) -> Path:
    """``path`` as given if it exists from the working directory, else under the project root (where
    ``params.yaml`` and ``data/`` live), so the env works from any directory and a missing file's error
    names the project's folder."""
    path = Path(path)
    if path.is_absolute() or path.exists():
        return path
    return Path(__file__).resolve().parents[2] / path


def _override(env: EnvParams, overrides: dict) -> EnvParams:
    """EnvParams with keyword overrides, validated like params.yaml."""
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(EnvParams)})
    if unknown:
        raise ConfigError(f"unknown env option {unknown[0]}: valid options are {', '.join(f.name for f in dataclasses.fields(EnvParams))}")
    return params_section(EnvParams, {**dataclasses.asdict(env), **overrides}, "env")
