"""Evaluation: fixed episode lists, documented metrics keys, and the grasp check's two verdicts."""

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from processes import group_processes, wait_until_group_ends

from dqpipe.compute_record import package_versions
from dqpipe.env import ReachEnv
from dqpipe.errors import ConfigError
from dqpipe.evaluate import evaluate_agent, evaluation_episodes, oracle_policy, run_episode
from dqpipe.learn.agent import make_agent
from dqpipe.learn.train import RunPaths, TrainingRun
from dqpipe.manipulation import grasp_and_carry_home
from dqpipe.stats import interval
from dqpipe.tables import write_rows_csv
from dqpipe.task import EpisodeSpec, episode_list


@pytest.fixture(scope="module")
def tiny_model(small_params, scene_assets, tmp_path_factory):
    p = small_params
    params = dataclasses.replace(
        p,
        scene=dataclasses.replace(p.scene, camera_resolution=24),
        env=dataclasses.replace(p.env, max_steps=6),
        sac=dataclasses.replace(p.sac, batch_size=8, buffer_size=200, learning_starts=12, torch_threads=1),
        finetune=dataclasses.replace(p.finetune, steps=24, eval_every=24, eval_episodes=2, warmup_steps=12),
        evaluate=dataclasses.replace(p.evaluate, episodes=4), workers=1,
        objects=dataclasses.replace(p.objects, held_out=()),
    )
    root = tmp_path_factory.mktemp("evaluate")
    TrainingRun(params, "finetune", RunPaths(root / "run", root / "metrics"), scene_dir=scene_assets.scene_dir,
                objects_manifest=scene_assets.objects_manifest, progress_bar=False).run()
    return params, root / "run" / "best_model.zip"


def test_loading_an_agent_leaves_the_process_random_generators_alone(tiny_model):
    """SB3's load seeds torch's, numpy's and Python's global generators from the saved model's seed. Regression: a
    validation round in the training process (``workers: 1``) so restarted the training's random draws after every
    round, and a run with one worker differed from one with two, although no result may depend on ``workers``."""
    import random

    import torch

    from dqpipe.learn.agent import load_agent

    params, model_path = tiny_model
    torch.manual_seed(123), np.random.seed(123), random.seed(123)
    torch.rand(3), np.random.rand(3), random.random()  # states no seed gives
    before = torch.get_rng_state(), np.random.get_state(), random.getstate()
    load_agent(model_path, params.scene.camera_resolution)
    after = torch.get_rng_state(), np.random.get_state(), random.getstate()
    assert torch.equal(before[0], after[0])
    assert all(np.array_equal(a, b) for a, b in zip(before[1], after[1])) and before[2] == after[2]


def test_a_path_that_is_no_saved_agent_gets_one_line_with_the_fix(tmp_path):
    """Regression: a truncated or foreign file, a zip without an agent's contents, or the run folder instead of its
    .zip ended in SB3's ValueError, KeyError or an IsADirectoryError traceback."""
    import zipfile

    from dqpipe.errors import AssetError
    from dqpipe.learn.agent import load_agent

    garbage = tmp_path / "garbage.zip"
    garbage.write_bytes(b"not a zip")
    hollow = tmp_path / "hollow.zip"
    with zipfile.ZipFile(hollow, "w") as archive:
        archive.writestr("data", "{}")
    for path in (garbage, hollow):
        with pytest.raises(AssetError, match=f"model {path} is not a saved agent .*: re-run the stage that wrote it"):
            load_agent(path, 32)
    with pytest.raises(AssetError, match="is a folder: give the .zip inside it"):
        load_agent(tmp_path, 32)


def test_a_model_of_another_image_size_gets_one_line_with_the_fix(short_episode_params, scene_assets, tmp_path):
    # A 32 px model evaluated under 48 px params failed deep in SB3's predict with a traceback.
    env = ReachEnv(params=short_episode_params, object_ids=short_episode_params.objects.train,
                   scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest)
    make_agent(env, short_episode_params.sac, 7).save(tmp_path / "agent.zip")
    env.close()
    params = dataclasses.replace(short_episode_params,
                                 scene=dataclasses.replace(short_episode_params.scene, camera_resolution=48))
    with pytest.raises(ConfigError, match="sees 32 px images but scene.camera_resolution is 48: pass the --params"):
        evaluate_agent(params, tmp_path / "agent.zip", scene_dir=scene_assets.scene_dir,
                       objects_manifest=scene_assets.objects_manifest)


@pytest.mark.slow
def test_evaluation_writes_every_documented_key(tiny_model, scene_assets, tmp_path):
    params, model = tiny_model
    # The held-out split uses one of the scene's objects under another role.
    params = dataclasses.replace(params, objects=dataclasses.replace(params.objects, train=("061_foam_brick",), pretrain=("061_foam_brick",), held_out=("005_tomato_soup_can",)))
    metrics, per_object, rows = evaluate_agent(params, model, scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest)
    assert metrics["episodes"] == 4 and metrics["wall_seconds"] > 0  # the run table's wall time includes it
    # Regression: top-level copies of the params' names made `dvc exp show` rename the param columns
    # (params.yaml:reward), so `--keep '^reward$'` hid them.
    top_level_params = set(dataclasses.asdict(params))
    assert not set(metrics) & top_level_params
    assert metrics["run"]["reward"] == params.reward and metrics["run"]["seed"] == params.seed
    assert metrics["packages"] == package_versions()  # what computed the episodes (no stage depends on it)
    sections = [metrics, metrics["held_out"], metrics["oracle"], metrics["held_out"]["oracle"],
                metrics["ablation"]["shuffled_images"]]
    sections += [split["baselines"][name] for split in (metrics, metrics["held_out"]) for name in ("do_nothing", "blind")]
    assert "ablation" not in metrics["held_out"]  # the camera check runs on the training objects
    for section in sections:
        assert np.isfinite(section["reach"]["linear_error_m"]["mean"])
        assert np.isfinite(section["reach"]["angle_error_rad"]["mean"])
        assert 0.0 <= section["reach"]["success_20mm"] <= 1.0
        assert 0.0 <= section["grasp"]["success_rate"] <= 1.0
        assert 0.0 <= section["reach"]["object_touched"] <= 1.0
        assert {"mean", "ci95_low", "ci95_high", "std", "n"} <= set(section["reach"]["linear_error_m"])
    assert set(per_object["train"]["agent"]) == {"061_foam_brick"}
    assert set(per_object["held_out"]["oracle"]) == {"005_tomato_soup_can"}
    assert per_object["train"]["agent"]["061_foam_brick"]["episodes"] == 4
    # (agent, oracle, do_nothing, blind) × (train, held_out) + shuffled_images on train, × episodes
    assert len(rows) == (4 * 2 + 1) * 4
    path = tmp_path / "eval_episodes.csv"
    write_rows_csv(path, rows)
    with path.open() as handle:
        table = list(csv.DictReader(handle))
    assert {"policy", "split", "episode_seed", "object_id", "linear_error_m", "angle_error_rad", "euler_error_rad",
            "table_contacts", "object_contacts",
            "angle_error_equivalent_rad", "target_switch_margin_rad", "tcp_x_m", "tcp_qw", "target_z_m", "target_qx",
            "success_20mm", "grasp_success"} <= set(table[0])
    for section in sections:
        equivalent = section["reach"]["angle_error_equivalent_rad"]["mean"]
        assert 0 <= equivalent <= section["reach"]["angle_error_rad"]["mean"] + 1e-9
    # Every summary is its policy's own rows, recomputed here from the rows alone (a summary of the wrong policy's
    # rows, or a success flag with its comparison turned round, would pass every check above).
    located = {("agent", "train"): metrics, ("agent", "held_out"): metrics["held_out"],
               ("oracle", "train"): metrics["oracle"], ("oracle", "held_out"): metrics["held_out"]["oracle"],
               ("shuffled_images", "train"): metrics["ablation"]["shuffled_images"]}
    located |= {(name, split): (metrics if split == "train" else metrics["held_out"])["baselines"][name]
                for name in ("do_nothing", "blind") for split in ("train", "held_out")}
    for (policy, split), section in located.items():
        own = [r for r in rows if r["policy"] == policy and r["split"] == split]
        assert len(own) == 4, (policy, split)
        for key in ("linear_error_m", "angle_error_rad"):
            assert section["reach"][key]["mean"] == pytest.approx(np.mean([r[key] for r in own])), (policy, split, key)
        assert section["reach"]["success_20mm"] == np.mean([r["linear_error_m"] < 0.02 for r in own]), (policy, split)
        assert section["grasp"]["success_rate"] == np.mean([bool(r["grasp_success"]) for r in own]), (policy, split)
    # The oracle is the reference: on the same episodes it is at least as close as this tiny agent.
    assert metrics["oracle"]["reach"]["linear_error_m"]["mean"] <= metrics["reach"]["linear_error_m"]["mean"]
    assert len(metrics["blind_pose"]["position_m"]) == 3 and len(metrics["blind_pose"]["quat_xyzw"]) == 4


@pytest.mark.slow
def test_each_evaluation_episode_is_the_episode_run_alone(tiny_model, scene_assets):
    """Regression: every policy ran its episode list in one env, and after a grasp PyBullet keeps state across a
    reset, so an episode that followed a grasp differed from the same episode run alone (return, errors and the
    grasp's outcome). Full-length episodes on the can, where the oracle grips it: each row must be the episode
    run in an env of its own."""
    params, model = tiny_model
    can = ("005_tomato_soup_can",)
    params = dataclasses.replace(
        params, objects=dataclasses.replace(params.objects, pretrain=can, train=can, held_out=()),
        env=dataclasses.replace(params.env, max_steps=20),
        evaluate=dataclasses.replace(params.evaluate, episodes=2, blind_episodes=2))
    _, _, rows = evaluate_agent(params, model, scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest)
    oracle_rows = [r for r in rows if r["policy"] == "oracle"]
    assert oracle_rows[0]["grasp_fingers_in_contact_after_close"] >= 2  # a real grip before the episodes compared
    for index, spec in enumerate(evaluation_episodes(params, can)[1:], start=1):
        env = ReachEnv(params=params, object_ids=can, observation="state", scene_dir=scene_assets.scene_dir,
                       objects_manifest=scene_assets.objects_manifest)
        alone = run_episode(env, oracle_policy, spec, grasp=params.evaluate.grasp)
        env.close()
        for key in ("return", "linear_error_m", "angle_error_rad", "grasp_lift_m", "grasp_success"):
            assert oracle_rows[index][key] == alone[key], (index, key)


def test_evaluation_rows_depend_on_neither_the_worker_count_nor_torch_s_threads(tiny_model, scene_assets):
    """Each episode runs in an env of its own, so ``workers`` processes run them at once: the rows (and so
    every figure) are those of one worker. Regression: the agent acted with torch's thread count, by default the
    machine's cores, and its actions, so its rows, differed in the last bits between thread counts."""
    import torch

    params, model = tiny_model
    params = dataclasses.replace(params, objects=dataclasses.replace(params.objects, held_out=()),
                                 evaluate=dataclasses.replace(params.evaluate, episodes=1, blind_episodes=2))
    threads = torch.get_num_threads()
    outputs = []
    try:
        for torch_threads, workers in ((2, 1), (1, 1), (1, 2)):
            torch.set_num_threads(torch_threads)
            run = dataclasses.replace(params, workers=workers)
            metrics, per_object, rows = evaluate_agent(run, model, scene_dir=scene_assets.scene_dir,
                                                       objects_manifest=scene_assets.objects_manifest)
            assert torch.get_num_threads() == torch_threads  # the evaluation leaves the caller's threads alone
            metrics.pop("wall_seconds")
            outputs.append(json.dumps([metrics, per_object, rows], default=str))  # NaN equals NaN here
    finally:
        torch.set_num_threads(threads)
    assert len(json.loads(outputs[0])[2]) == 5  # agent, camera check and three baselines
    assert outputs[0] == outputs[1], "the rows depend on torch's thread count"
    assert outputs[1] == outputs[2], "the rows depend on the number of worker processes"


@pytest.mark.slow
def test_ctrl_c_during_an_evaluation_in_workers_gives_one_line_and_leaves_no_process(tiny_model, scene_assets, tmp_path):
    """A Ctrl-C reaches the whole process group, workers and their fork server included: the stage exits 130 with
    its one line, no worker prints a traceback, none is left running, and nothing is written."""
    params, model = tiny_model
    params_file = tmp_path / "params.yaml"
    params_file.write_text(json.dumps(dataclasses.asdict(
        dataclasses.replace(params, workers=2))))
    root = Path(__file__).resolve().parents[1]
    stage = subprocess.Popen(
        [sys.executable, str(root / "stages" / "evaluate.py"), "--params", str(params_file), "--model", str(model),
         "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest),
         "--metrics-dir", str(tmp_path / "metrics")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # as in a terminal, not a background job
    try:
        deadline = time.monotonic() + 120
        while len(group_processes(stage.pid)) < 4 and stage.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)  # the stage, its fork server and its 2 workers (a fixed wait landed in a cold setup)
        time.sleep(1.0)  # some episodes run (the evaluation takes longer)
        os.killpg(stage.pid, signal.SIGINT)
        _, err = stage.communicate(timeout=120)
    finally:
        if stage.poll() is None:
            os.killpg(stage.pid, signal.SIGKILL)
    assert stage.returncode == 130, err[-2000:]
    lines = [line for line in err.splitlines() if not line.startswith("pybullet build time")]
    assert lines == ["interrupted: finished outputs are kept; re-run to continue"], err[-2000:]
    assert not (tmp_path / "metrics").exists()
    assert wait_until_group_ends(stage.pid) == []  # no worker, no fork server


def test_best_fixed_pose_is_the_geometric_median_and_orientation_medoid():
    from scipy.spatial.transform import Rotation

    from dqpipe.evaluate import best_fixed_pose

    down = Rotation.from_euler("x", np.pi)
    yaws = [0.0, 0.1, 0.2, 3.0]  # the outlier must not pull the medoid
    targets = [(np.array([x, -0.5, 0.1]), (Rotation.from_euler("z", yaw) * down).as_quat())
               for x, yaw in zip([0.0, 0.01, 0.02, 0.5], yaws)]
    position, quat = best_fixed_pose(targets)
    assert 0.01 <= position[0] <= 0.02 + 1e-6  # a median, not the mean (0.13)
    assert position[1:] == pytest.approx([-0.5, 0.1], abs=1e-6)
    assert np.allclose(np.abs(quat @ targets[1][1]), 1.0)


def test_blind_and_do_nothing_baselines_read_no_target(env):
    """Blind steers to one fixed pose whatever the episode; do-nothing stays home."""
    from dqpipe.evaluate import do_nothing_policy, fixed_pose_policy

    fixed = (np.array([0.0, -0.5, 0.15]), env.robot.home_quat_xyzw)
    ends = []
    for spec in (EpisodeSpec("005_tomato_soup_can", (0.1, -0.6), 0.0), EpisodeSpec("061_foam_brick", (-0.1, -0.4), 1.0)):
        row = run_episode(env, fixed_pose_policy(*fixed), spec)
        ends.append(env.arm.tcp_pose()[0])
        assert row["linear_error_m"] > 0.05
    np.testing.assert_allclose(ends[0], ends[1], atol=0.002)
    np.testing.assert_allclose(ends[0], fixed[0], atol=0.002)
    start = env.reset(seed=0, options={"episode": EpisodeSpec("061_foam_brick", (0.0, -0.5), 0.0)})[1]["tcp_position"]
    row = run_episode(env, do_nothing_policy, EpisodeSpec("061_foam_brick", (0.0, -0.5), 0.0))
    np.testing.assert_allclose(env.arm.tcp_pose()[0], start, atol=0.003)


def test_episode_lists_give_each_episode_its_own_reset_noise(small_params):
    specs = episode_list(5, 6, small_params.objects.train, small_params.scene.spawn_center_xy_m,
                         small_params.scene.spawn_half_extent_m)
    assert len({spec.reset_seed for spec in specs}) == 6
    assert specs == episode_list(5, 6, small_params.objects.train, small_params.scene.spawn_center_xy_m,
                                 small_params.scene.spawn_half_extent_m)


def test_episode_list_is_the_same_for_every_reward_and_seed(small_params):
    args = (small_params.evaluate.episode_seed, 10, small_params.objects.train,
            small_params.scene.spawn_center_xy_m, small_params.scene.spawn_half_extent_m)
    for reward, seed in (("dq", 1), ("euler", 2)):
        params = dataclasses.replace(small_params, reward=reward, seed=seed)
        assert episode_list(params.evaluate.episode_seed, *args[1:]) == episode_list(*args)


@pytest.fixture
def env(scene_assets, small_params):
    env = ReachEnv(params=small_params, scene_dir=scene_assets.scene_dir,
                   objects_manifest=scene_assets.objects_manifest, object_ids=scene_assets.object_ids)
    yield env
    env.close()


def test_grasp_after_a_scripted_reach_succeeds_and_is_judged_by_its_params(env, small_params):
    spec = EpisodeSpec("005_tomato_soup_can", (0.05, -0.5), 0.7)
    grasp = small_params.evaluate.grasp
    row = run_episode(env, oracle_policy, spec, grasp=grasp)
    assert row["linear_error_m"] < 0.005
    assert row["grasp_success"] and row["grasp_fingers_in_contact"] >= 2 and row["grasp_lift_m"] > grasp.min_lift_m
    # The same episode judged against 5 cm more lift than it made (it ends at home, ~0.3 m up): a failure.
    strict = dataclasses.replace(grasp, min_lift_m=row["grasp_lift_m"] + 0.05)
    again = run_episode(env, oracle_policy, spec, grasp=strict)
    assert again["grasp_fingers_in_contact"] >= 2 and not again["grasp_success"]


def test_a_box_reached_the_other_way_round_is_an_equivalent_grasp(env):
    """The foam brick (two-fold footprint) reached at its target turned by π about the table normal: the angle
    to the task's target is about π, to the nearest equivalent grasp about 0, and the final poses are recorded."""
    from scipy.spatial.transform import Rotation

    assert env.catalogue["061_foam_brick"].symmetry == 2

    def other_way_round(observation, env):
        turned = (Rotation.from_euler("z", np.pi) * Rotation.from_quat(env.target_quat_xyzw)).as_quat()
        return env.oracle_action(goal_quat_xyzw=turned)

    row = run_episode(env, other_way_round, EpisodeSpec("061_foam_brick", (0.0, -0.5), 0.3))
    assert row["angle_error_rad"] > np.pi - 0.1 and row["angle_error_equivalent_rad"] < 0.1
    assert 0 <= row["target_switch_margin_rad"] <= np.pi / 2
    tcp = np.array([row[f"tcp_{a}_m"] for a in "xyz"])
    target = np.array([row[f"target_{a}_m"] for a in "xyz"])
    assert np.linalg.norm(tcp - target) == pytest.approx(row["linear_error_m"])
    tcp_quat, target_quat = ([row[f"{p}_q{a}"] for a in "xyzw"] for p in ("tcp", "target"))
    relative = Rotation.from_quat(tcp_quat).inv() * Rotation.from_quat(target_quat)
    assert relative.magnitude() == pytest.approx(row["angle_error_rad"], abs=1e-6)
    # The oracle reaches the task's own target: both angles agree there.
    row = run_episode(env, oracle_policy, EpisodeSpec("061_foam_brick", (0.0, -0.5), 0.3))
    assert row["angle_error_equivalent_rad"] == pytest.approx(row["angle_error_rad"], abs=1e-6) and row["angle_error_rad"] < 0.05


def test_with_the_nearest_symmetric_target_a_box_reached_the_other_way_round_is_paid_as_reached(
        scene_assets, small_params, env):
    """``env.symmetric_target: nearest``: the reward measures to the equivalent grasp nearest the TCP, chosen
    again after every step, so the foam brick reached turned by π ends at its target (angle ~0, not ~π) and is
    paid for it; the target never jumps with the object (no switch margin)."""
    from scipy.spatial.transform import Rotation

    from dqpipe.task import equivalent_angle_error

    nearest = ReachEnv(params=small_params, scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest,
                       object_ids=scene_assets.object_ids, reward_form="progress", symmetric_target="nearest")
    home = ReachEnv(params=small_params, scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest,
                    object_ids=scene_assets.object_ids, reward_form="progress")
    spec = EpisodeSpec("061_foam_brick", (0.0, -0.5), 0.3)
    rows, errors = {}, []
    try:
        for name, reach_env in (("nearest", nearest), ("home", home)):
            reach_env.reset(seed=0, options={"episode": spec})
            home_target = reach_env.home_target_quat_xyzw.copy()
            turned = (Rotation.from_euler("z", np.pi) * Rotation.from_quat(home_target)).as_quat()
            episode_return = 0.0
            for _ in range(small_params.env.max_steps):
                _, reward, _, _, info = reach_env.step(reach_env.oracle_action(goal_quat_xyzw=turned))
                episode_return += reward
                if name == "nearest":
                    # The error the reward measured is the equivalent angle to the (fixed) home target.
                    errors.append((info["dq_theta"], equivalent_angle_error(info["tcp_quaternion_xyzw"], home_target, 2)))
            rows[name] = {"return": episode_return, "angle": info["angle_error_rad"],
                          "margin": reach_env.task.target_switch_margin()}
    finally:
        nearest.close()
        home.close()
    np.testing.assert_allclose(*zip(*errors), atol=1e-6)
    assert rows["nearest"]["angle"] < 0.05 and rows["home"]["angle"] > np.pi - 0.1
    assert rows["nearest"]["return"] > rows["home"]["return"] + 1.0
    assert np.isnan(rows["nearest"]["margin"]) and 0 <= rows["home"]["margin"] <= np.pi / 2


def test_grasp_of_an_untouched_object_fails(env, small_params):
    env.reset(seed=0, options={"episode": EpisodeSpec("005_tomato_soup_can", (0.1, -0.6), 0.0)})
    # The TCP is still at home, far above the can.
    outcome = grasp_and_carry_home(env.robot, env.world, env.object_body, small_params.evaluate.grasp)
    assert not outcome["success"] and outcome["fingers_in_contact"] == 0 and abs(outcome["lift_m"]) < 0.01


def test_the_carry_keeps_the_reach_s_joint_step_guard_and_counts_its_refusals(env, small_params):
    """Regression: the grasp's carry called the IK without ``env.max_joint_step_rad``, so where the nearest solution
    lay on another branch (a 2.9 rad jump at the top of a lift) the arm thrashed there, and no refusal was counted.
    A target half a metre off is one the guard refuses: the arm holds, and the refusal is returned."""
    from dqpipe.manipulation import _track

    env.reset(seed=0, options={"episode": EpisodeSpec("005_tomato_soup_can", (0.1, -0.6), 0.0)})
    position, quat = env.robot.tcp_pose()
    before = np.array(env.robot.arm.joint_positions())
    assert _track(env.robot, env.world, position + np.array([0.5, 0.0, -0.3]), quat, 10)
    np.testing.assert_allclose(env.robot.arm.joint_positions(), before, atol=0.02)
    assert not _track(env.robot, env.world, position, quat, 10)  # where it is: no refusal
    outcome = grasp_and_carry_home(env.robot, env.world, env.object_body, small_params.evaluate.grasp)
    assert outcome["ik_failures"] == 0  # from home, up and back home: small steps all the way


def test_interval():
    summary = interval([1.0, 2.0, 3.0])
    assert summary["mean"] == 2.0 and summary["std"] == 1.0
    assert summary["ci95_high"] - 2.0 == pytest.approx(4.302653 / np.sqrt(3), rel=1e-5)
    # Regression: one value gave std 0 and a zero-width interval, in every eval.json and aggregate.json.
    assert interval([0.4]) == {"mean": 0.4, "std": None, "ci95_low": None, "ci95_high": None, "n": 1}
    assert interval([])["n"] == 0 and interval([])["ci95_low"] is None


@given(st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=200), st.sampled_from([0.9, 0.95, 0.99]))
def test_the_interval_is_scipy_s_t_interval_to_the_bit(values, confidence):
    """The t quantile comes from ``scipy.special.stdtrit``, so that no stage imports scipy.stats: the same numbers
    as ``scipy.stats.t.ppf``, so no committed figure changes."""
    from scipy import stats

    summary = interval(values, confidence)
    n = len(values)
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * np.std(values, ddof=1) / np.sqrt(n))
    assert summary["ci95_high"] == summary["mean"] + half and summary["ci95_low"] == summary["mean"] - half


def test_the_share_of_reaches_that_touched_the_object_is_summarised_where_the_rows_count_them():
    from dqpipe.stats import summarize_reach
    row = {"linear_error_m": 0.1, "angle_error_rad": 0.2, "euler_error_rad": 0.3, "return": 1.0, "success_20mm": False}
    rows = [{**row, "object_contacts": n} for n in (0, 3, 0, 1)]
    assert summarize_reach(rows)["object_touched"] == 0.5  # 2 of 4 episodes touched it, however often
    assert "object_touched" not in summarize_reach([row, row])  # episode tables from before it was counted
