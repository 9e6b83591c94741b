"""The reach env on a real PyBullet scene built from the offline mirror."""

import dataclasses
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import dqpipe  # noqa: F401  (registers dqpipe/ReachUR5e-v0)
from dqpipe import rewards
from dqpipe.errors import ConfigError
from dqpipe.task import EpisodeSpec


@pytest.fixture
def make_env(scene_assets, small_params):
    envs = []

    def make(**kwargs):
        kwargs.setdefault("reward", "dq")
        kwargs.setdefault("object_ids", scene_assets.object_ids)
        env = gymnasium.make(
            "dqpipe/ReachUR5e-v0",
            params=small_params,
            scene_dir=scene_assets.scene_dir,
            objects_manifest=scene_assets.objects_manifest,
            **kwargs,
        )
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()


@pytest.mark.parametrize("reward", ["dq", "euler"])
@pytest.mark.parametrize("reward_form", ["eq9", "progress"])
@pytest.mark.parametrize("action_space", ["pose", "position"])
def test_gymnasium_and_sb3_env_checkers_pass(make_env, reward, reward_form, action_space):
    env = make_env(reward=reward, reward_form=reward_form, action_space=action_space, max_steps=5)
    assert env.action_space.shape == ((6,) if action_space == "pose" else (3,))
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=False)


@pytest.mark.parametrize("reward_form", ["eq9", "progress"])
def test_each_step_pays_the_reward_of_its_measure_and_form_from_the_poses_it_reports(make_env, small_params,
                                                                                      reward_form):
    """The env's reward is rewards.reward of the chosen measure on the poses its info reports, step by step; and the
    two measures pay differently on the same episode and actions (an env that ignored ``reward`` would not)."""
    paid = {}
    for name in ("dq", "euler", "euler_wrapped"):
        env = make_env(reward=name, reward_form=reward_form, max_steps=6)
        _, info = env.reset(seed=5)
        actions = np.random.default_rng(0).uniform(-1, 1, (6, *env.action_space.shape)).astype(np.float32)
        measure = rewards.error_function(name)

        def pose_error(info):
            return measure(info["tcp_position"], info["tcp_quaternion_xyzw"], info["target_position"],
                           info["target_quaternion_xyzw"])

        previous, paid[name] = pose_error(info), []
        for action in actions:
            _, reward, _, _, info = env.step(action)
            error = pose_error(info)
            expected = rewards.reward(error, previous, small_params.reward_params, form=reward_form,
                                      rotation_controlled=small_params.env.action_space == "pose",
                                      table_contact=info["table_contact"])
            assert reward == pytest.approx(expected, rel=1e-12, abs=1e-12)
            previous = error
            paid[name].append(reward)
    assert not np.allclose(paid["dq"], paid["euler"])


def test_observation_and_info_contract(make_env):
    env = make_env(privileged=True)
    observation, info = env.reset(seed=3)
    assert observation["images"].shape == (6, 32, 32) and observation["images"].dtype == np.uint8
    assert observation["tcp"].shape == (9,) and observation["target"].shape == (9,)
    for key in ("tcp_position", "tcp_quaternion_xyzw", "target_position", "target_quaternion_xyzw",
                "linear_error_m", "angle_error_rad", "euler_error_rad", "dq_theta", "dq_d", "object_id"):
        assert key in info
    assert 0.0 <= info["angle_error_rad"] <= np.pi
    assert info["dq_d"] == pytest.approx(info["linear_error_m"] / 2, abs=1e-9)


@pytest.mark.parametrize("reward_form", ["eq9", "progress"])
def test_step_towards_the_target_is_rewarded_and_away_punished(make_env, reward_form):
    env = make_env(reward_form=reward_form)
    env.reset(seed=1)
    towards = env.unwrapped.oracle_action()
    _, reward, *_ = env.step(towards)
    assert reward > 0
    _, reward, *_ = env.step(-towards)
    assert reward < 0
    if reward_form == "eq9":
        assert abs(reward) <= env.unwrapped.params.reward_params.eta


def test_state_observation_renders_no_camera(make_env):
    env = make_env(observation="state")
    observation, _ = env.reset(seed=2)
    assert set(observation) == {"tcp", "target"}
    observation, *_ = env.step(env.action_space.sample())
    assert set(observation) == {"tcp", "target"}


def test_seeded_resets_are_identical(make_env):
    first, second = make_env(), make_env()
    a, _ = first.reset(seed=11)
    b, _ = second.reset(seed=11)
    np.testing.assert_array_equal(a["images"], b["images"])
    np.testing.assert_array_equal(a["tcp"], b["tcp"])
    action = np.full(6, 0.3, dtype=np.float32)
    a, *_ = first.step(action)
    b, *_ = second.step(action)
    np.testing.assert_array_equal(a["images"], b["images"])
    c, _ = first.reset(seed=12)
    assert not np.array_equal(a["tcp"], c["tcp"])


@pytest.mark.parametrize("object_id", ["061_foam_brick", "005_tomato_soup_can"])
def test_scripted_controller_reaches_the_target(make_env, object_id):
    """Proof that the task, the IK and the action scaling allow 5 mm / 0.05 rad within the budget."""
    env = make_env()
    unwrapped = env.unwrapped
    for yaw in (-2.5, 0.0, 1.9):
        spec = EpisodeSpec(object_id, (0.08, -0.55), yaw)
        env.reset(seed=0, options={"episode": spec})
        for _ in range(unwrapped.cfg.max_steps):
            _, _, terminated, truncated, info = env.step(unwrapped.oracle_action())
            assert not terminated
            if truncated:
                break
        assert info["linear_error_m"] < 0.005
        assert info["angle_error_rad"] < 0.05


def test_table_contact_is_counted_and_never_ends_the_episode(make_env):
    """Ending early would forfeit the remaining rewards and entropy bonus (and escape Eq. 9's penalties)."""
    env = make_env(min_tcp_height_m=-0.2, max_steps=25)
    env.reset(seed=0, options={"episode": EpisodeSpec("061_foam_brick", (0.1, -0.35), 0.0)})
    down = np.array([0, 0, -1, 0, 0, 0], dtype=np.float32)
    contacts = 0
    for step in range(25):
        _, _, terminated, truncated, info = env.step(down)
        assert not terminated
        contacts += info["table_contact"]
        assert truncated == (step == 24)
    assert contacts > 0
    assert info["episode_events"]["table_contacts"] == contacts


def test_touching_the_object_is_counted(make_env):
    """Under reach_object: static the object cannot give way to a hand that presses on it, as a real one would: the
    episode rows count such touches (``object_contacts``), so a grasp that followed one can be told apart."""
    down = np.array([0, 0, -1, 0, 0, 0], dtype=np.float32)
    counts = {}
    for where, spawn_xy in (("under the hand", (0.0, -0.45)), ("far from it", (0.3, -0.45))):
        env = make_env(min_tcp_height_m=-0.2, max_steps=20, observation="state")  # no camera needed
        env.reset(seed=0, options={"episode": EpisodeSpec("061_foam_brick", spawn_xy, 0.0)})
        touches = 0
        for _ in range(20):
            *_, info = env.step(down)
            touches += info["object_contact"]
        assert info["episode_events"]["object_contacts"] == touches
        counts[where] = touches
    assert counts["under the hand"] > 0 and counts["far from it"] == 0


def test_the_tcp_floor_keeps_the_open_fingers_off_the_table(make_env, small_params):
    """env.min_tcp_height_m is a floor for the TCP that the open fingers clear: driven straight down, the hand
    stops at the floor without touching the table (they reach about 30 mm below the TCP:
    benchmarks/finger_reach.py)."""
    env = make_env(max_steps=25)
    env.reset(seed=0, options={"episode": EpisodeSpec("061_foam_brick", (0.1, -0.35), 0.0)})
    unwrapped = env.unwrapped
    down = np.array([0, 0, -1, 0, 0, 0], dtype=np.float32)
    for _ in range(25):
        _, _, _, _, info = env.step(down)
        assert not info["table_contact"]
    tcp, _ = unwrapped.arm.tcp_pose()
    height = tcp[2] - unwrapped.robot.table_top_base_z_m
    assert height == pytest.approx(small_params.env.min_tcp_height_m, abs=0.005)


def _sweep_through_object(env, spec):
    """Drive the open hand sideways through the object at grasp height; return the object's displacement (m)."""
    env.reset(seed=0, options={"episode": spec})
    unwrapped = env.unwrapped
    start, _ = unwrapped.object_pose()
    target = unwrapped.target_position
    for _ in range(25):  # above the object, aligned, then down to grasp height beside it
        tcp, _ = unwrapped.arm.tcp_pose()
        aim = target + np.array([0.12, 0.0, 0.0])  # beside it along the fingers' closing axis
        action = np.zeros(6, dtype=np.float32)
        action[:3] = np.clip((aim - tcp) / unwrapped.cfg.max_step_m, -1, 1)
        env.step(action)
    for _ in range(8):  # sweep across it: a finger pushes it
        env.step(np.array([-1, 0, 0, 0, 0, 0], dtype=np.float32))
    end, _ = unwrapped.object_pose()
    return float(np.linalg.norm(end - start))


@pytest.mark.parametrize("reach_object", ["static", "dynamic"])
def test_object_is_held_while_reaching_only_when_static(make_env, reach_object):
    env = make_env(reach_object=reach_object, max_steps=40)
    moved = _sweep_through_object(env, EpisodeSpec("005_tomato_soup_can", (0.0, -0.5), 0.0))
    if reach_object == "static":
        assert moved < 1e-4
    else:
        assert moved > 0.05


@pytest.mark.parametrize("reach_object", ["static", "dynamic"])
def test_the_target_is_the_grasp_of_where_the_object_is_after_each_step(make_env, reach_object):
    """With ``reach_object: dynamic`` the arm can push the object: the target (so the reward, the oracle and the
    errors) follows it. Regression: it stayed where the object was at reset. A held object does not move, and
    its target is the reset's, bit for bit."""
    env = make_env(reach_object=reach_object, max_steps=40)
    _, info = env.reset(seed=0, options={"episode": EpisodeSpec("061_foam_brick", (0.0, -0.5), 0.0)})
    unwrapped = env.unwrapped
    at_reset = np.array(info["target_position"])
    position, quat = unwrapped.object_pose()
    # Moved 6 cm as a push would move it (only the free object: a held one cannot be pushed).
    if reach_object == "dynamic":
        unwrapped.world.set_body_pose(unwrapped.object_body,
                                      *unwrapped.world.pose_base_to_world(position + [0.06, 0.0, 0.0], quat))
    _, _, _, _, info = env.step(np.zeros(6, dtype=np.float32))
    moved_to, _ = unwrapped.object_pose()
    if reach_object == "dynamic":
        assert np.allclose(info["target_position"][:2], moved_to[:2], atol=1e-9)
        assert info["target_position"][0] == pytest.approx(at_reset[0] + 0.06, abs=0.005)
    else:
        assert np.array_equal(info["target_position"], at_reset)


def test_the_table_and_finger_friction_come_from_the_scene_params(scene_assets, small_params):
    """``scene.table_friction`` and ``scene.finger_pad_friction`` (were literals of the code) reach PyBullet."""
    import pybullet as p

    from dqpipe.env import ReachEnv

    scene = dataclasses.replace(small_params.scene, table_friction=0.6, finger_pad_friction=1.3)
    env = ReachEnv(params=dataclasses.replace(small_params, scene=scene), scene_dir=scene_assets.scene_dir,
                   objects_manifest=scene_assets.objects_manifest)
    try:
        cid = env.world.client_id
        assert p.getDynamicsInfo(env.table_id, -1, physicsClientId=cid)[1] == pytest.approx(0.6)
        finger_links = [link for finger in env.robot.gripper.fingers.values() for link in finger.links]
        assert finger_links and all(p.getDynamicsInfo(env.robot.body, link, physicsClientId=cid)[1] == pytest.approx(1.3)
                                    for link in finger_links)
    finally:
        env.close()


def test_released_object_falls_with_its_real_mass(make_env):
    env = make_env(reach_object="static")
    env.reset(seed=0, options={"episode": EpisodeSpec("061_foam_brick", (0.0, -0.5), 0.0)})
    unwrapped = env.unwrapped
    position, quat = unwrapped.object_pose()
    unwrapped.world.set_body_pose(unwrapped.object_body, *unwrapped.world.pose_base_to_world(position + [0, 0, 0.05], quat))
    unwrapped.world.step(24)
    held, _ = unwrapped.object_pose()
    assert held[2] == pytest.approx(position[2] + 0.05, abs=1e-6)
    unwrapped.task.release_object()
    unwrapped.world.step(240)
    fallen, _ = unwrapped.object_pose()
    assert fallen[2] == pytest.approx(position[2], abs=0.005)
    # Pushed off the table's edge it lands on the ground (the base frame's z 0 is the table top), not in free fall.
    table_top_base_z = unwrapped.robot.table_top_base_z_m
    unwrapped.world.set_body_pose(unwrapped.object_body, *unwrapped.world.pose_base_to_world(
        np.array([0.0, -1.5, table_top_base_z + 0.05]), quat))
    unwrapped.world.step(2 * 240)
    landed, _ = unwrapped.object_pose()
    drop = unwrapped.scene.table_top_z_m - unwrapped.scene.ground_z_m
    assert landed[2] == pytest.approx(position[2] - drop, abs=0.02)


def test_a_repeated_object_is_moved_not_reloaded_and_held_again(make_env):
    """A reset of a world that has not stepped (the posed scenes reset one per scene) with the same object: it is
    moved to the new spawn pose (as placed by a fresh load), held static again even after a grasp released it, and
    knocked over only when free."""
    env = make_env(reach_object="static")
    unwrapped = env.unwrapped
    first = EpisodeSpec("061_foam_brick", (0.05, -0.5), 0.3)
    second = EpisodeSpec("061_foam_brick", (-0.08, -0.42), -1.2)
    env.reset(seed=0, options={"episode": first})
    body = unwrapped.object_body
    unwrapped.task.release_object()  # as the grasp does
    position, quat = unwrapped.object_pose()
    unwrapped.world.set_body_pose(body, *unwrapped.world.pose_base_to_world(position, [np.sin(0.5), 0, 0, np.cos(0.5)]))
    assert unwrapped.task.knocked_over()  # a free object tilted by 1 rad
    env.reset(seed=1, options={"episode": second})
    assert unwrapped.object_body == body and unwrapped.world.is_static(body)
    assert not unwrapped.task.knocked_over()
    reused = unwrapped.object_pose()
    fresh = make_env(reach_object="static").unwrapped
    fresh.reset(seed=1, options={"episode": second})
    # Exactly as a fresh load places it (before 2026-12-19 loadURDF's pose differed in the last bits).
    np.testing.assert_array_equal(reused[0], fresh.object_pose()[0])
    np.testing.assert_array_equal(reused[1], fresh.object_pose()[1])
    np.testing.assert_array_equal(unwrapped.target_position, fresh.target_position)
    # Another object replaces it.
    env.reset(seed=2, options={"episode": EpisodeSpec("005_tomato_soup_can", (0.0, -0.5), 0.0)})
    assert unwrapped.task.loaded_object_id == "005_tomato_soup_can"
    assert len(unwrapped.world.body_ids()) == len(fresh.world.body_ids())  # the brick is gone


def test_an_episode_replays_bit_for_bit_in_a_fresh_env_from_its_draws_and_actions(make_env):
    """What a resumed training run relies on: an episode in progress at a checkpoint, drawn again in a new
    process's env from its draw state and stepped with its actions, reaches the same observations as in the env
    that ran it after other episodes of the same object (pre-training's case)."""
    env = make_env(object_ids=["061_foam_brick"], privileged=True).unwrapped  # the target, as the aux head learns it
    actions = np.random.default_rng(5).uniform(-1, 1, (3, 4, 6)).astype(np.float32)
    episodes = []
    for episode, episode_actions in enumerate(actions):
        observations = [env.reset(seed=1 if episode == 0 else None)[0]]
        draw_state = env.episode_draw_state
        observations += [env.step(action)[0] for action in episode_actions]
        np.testing.assert_array_equal(np.array(env.episode_actions), episode_actions)
        assert not np.shares_memory(env.episode_actions[0], episode_actions)  # copies: a caller may reuse its array
        episodes.append((draw_state, observations))

    for (draw_state, live), episode_actions in zip(episodes, actions, strict=True):
        fresh = make_env(object_ids=["061_foam_brick"], privileged=True).unwrapped
        replayed = [fresh.reset(seed=1, options={"draw_state": draw_state})[0]]
        replayed += [fresh.step(action)[0] for action in episode_actions]
        for live_observation, replayed_observation in zip(live, replayed, strict=True):
            for key in live_observation:
                np.testing.assert_array_equal(live_observation[key], replayed_observation[key], err_msg=key)
        fresh.close()


def test_an_episode_is_the_same_whatever_the_env_ran_before(make_env, small_params):
    """Regression: PyBullet keeps solver state across a reset that no joint or body state shows (after a grasp
    always, after many reach episodes now and then), so an episode depended on the episodes its env had run before:
    a validation on what the training env had run, a resumed run's replay on the env it replays in. Each stepped
    episode now leaves its world behind, and an episode after a grasp is the episode in a fresh env."""
    from dqpipe.evaluate import oracle_policy, run_episode

    can = ["005_tomato_soup_can"]
    first = EpisodeSpec("005_tomato_soup_can", (0.02, -0.5), 0.4, reset_seed=3)
    second = EpisodeSpec("005_tomato_soup_can", (-0.06, -0.44), -0.9, reset_seed=4)
    grasp = small_params.evaluate.grasp
    env = make_env(object_ids=can, observation="state", max_steps=20)
    before = run_episode(env, oracle_policy, first, grasp=grasp)
    assert before["grasp_fingers_in_contact_after_close"] >= 2  # a real grip, which leaves solver state behind
    old_world = env.unwrapped.world
    after = run_episode(env, oracle_policy, second, grasp=grasp)
    assert env.unwrapped.world is not old_world and old_world.closed  # a fresh client, the old one disconnected
    alone = run_episode(make_env(object_ids=can, observation="state", max_steps=20), oracle_policy, second, grasp=grasp)
    np.testing.assert_equal(after, alone)  # every field exactly (NaN where both are)


def test_random_cartesian_steps_are_small_joint_motions(make_env):
    """With random actions: the TCP ends within 5 mm of the commanded goal in >= 99 % of steps and never
    5 cm away; no commanded joint step exceeds max_joint_step_rad (refused steps hold the arm)."""
    env = make_env(observation="state", max_steps=40)
    unwrapped = env.unwrapped
    rng = np.random.default_rng(0)
    errors, commanded = [], []
    for episode in range(20):
        env.reset(seed=episode)
        for _ in range(40):
            action = rng.uniform(-1, 1, 6)
            q_before = unwrapped.arm.joint_positions()
            start, _ = unwrapped.arm.tcp_pose()
            _, _, _, _, info = env.step(action)
            goal = start if info["ik_failed"] else info["goal_position"]
            errors.append(np.linalg.norm(info["tcp_position"] - goal))
            if not info["ik_failed"]:
                commanded.append(np.max(np.abs(unwrapped.robot.last_joint_command - q_before)))
    errors = np.asarray(errors)
    assert np.mean(errors < 0.005) >= 0.99
    assert errors.max() < 0.05
    assert max(commanded) <= unwrapped.cfg.max_joint_step_rad + 1e-12


def test_goals_are_clipped_to_the_workspace(make_env):
    env = make_env(observation="state", max_steps=40)
    env.reset(seed=0)
    up = np.array([0, 0, 1, 0, 0, 0], dtype=np.float32)
    for _ in range(40):
        _, _, _, _, info = env.step(up)
    assert info["tcp_position"][2] <= env.unwrapped.cfg.max_tcp_height_m + 0.005


def test_unknown_reward_and_option_are_refused(make_env):
    with pytest.raises(ConfigError, match="use one of dq, euler"):
        make_env(reward="typo")
    with pytest.raises(ConfigError, match="unknown env option max_stepz"):
        make_env(max_stepz=3)


def test_default_paths_resolve_from_the_project_root(tmp_path, monkeypatch):
    """Regression: gymnasium.make("dqpipe/ReachUR5e-v0") worked only from the repository root."""
    from dqpipe.env import project_path

    monkeypatch.chdir(tmp_path)
    root = Path(__file__).resolve().parents[1]
    assert project_path("params.yaml") == root / "params.yaml"
    assert project_path("data/scene") == root / "data" / "scene"  # built or not: the error then names it
    (tmp_path / "params.yaml").write_text("local")  # a file where the user runs wins
    assert project_path("params.yaml") == Path("params.yaml")
    assert project_path(tmp_path / "elsewhere") == tmp_path / "elsewhere"
