"""The benchmarks run on a real (small) scene and print their JSON: a benchmark that rots goes unnoticed."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_training_runs_on_the_scene_and_prints_its_figures(scene_assets):
    """Tiny sizes: the figures mean nothing here, only that (a), (b), (c) and the projection are all measured.
    Regression: it wrapped ``objects.pretrain`` (a tuple of ids) in another tuple and failed on any scene."""
    pretrain, *_ = scene_assets.object_ids
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_training.py"),
         "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest),
         "--env-steps", "6", "--train-steps", "6", "--warmup-steps", "1", "--validation-episodes", "1",
         "--set", f"objects.pretrain={pretrain}", f"objects.train=[{','.join(scene_assets.object_ids)}]",
         "objects.held_out=[]", "scene.camera_resolution=32", "sac.batch_size=8", "sac.torch_threads=1",
         "finetune.warmup_steps=8"],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    for key in ("env_step_ms", "minimal_scene_step_ms", "training_step_ms", "validation_episode_s"):
        assert report[key] > 0, key
    assert report["updates_timed"] > 0
    assert report["params"]["resolution"] == 32
    assert report["projected_full_run_min"]["total"] > 0
    assert report["machine"]["compute"]["precision"] in ("bf16", "fp32")  # a timing means little without its machine


def test_target_switch_finds_the_margins_the_evaluation_records(scene_assets, small_params, tmp_path):
    """The benchmark places each episode's object again from its row; the evaluation measured the margin in the
    episode itself (``target_switch_margin_rad``): the two must agree."""
    from dqpipe.env import ReachEnv
    from dqpipe.evaluate import do_nothing_policy, run_episodes
    from dqpipe.tables import write_rows_csv
    from dqpipe.task import episode_list

    env = ReachEnv(params=small_params, scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest,
                   object_ids=scene_assets.object_ids, observation="state")
    specs = episode_list(3, 6, scene_assets.object_ids, small_params.scene.spawn_center_xy_m,
                         small_params.scene.spawn_half_extent_m)
    rows = [{"policy": "agent", "split": "train", **row, "grasp_success": False}
            for row in run_episodes(env, do_nothing_policy, specs)]
    env.close()
    (tmp_path / "run" / "metrics").mkdir(parents=True)
    write_rows_csv(tmp_path / "run" / "metrics" / "eval_episodes.csv", rows)
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "target_switch.py"), str(tmp_path / "run"), "--near", "10",
         "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest)],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)["runs"]["run"]
    recorded = [r["target_switch_margin_rad"] for r in rows if r["target_switch_margin_rad"] == r["target_switch_margin_rad"]]
    assert recorded  # a two- or four-fold footprint among the scene's objects
    assert [e["margin_rad"] for e in report["near_episodes"]] == pytest.approx(recorded, abs=1e-3)
    assert report["all"]["episodes"] == 6 and report["near"]["episodes"] + report["elsewhere"]["episodes"] == 6


def test_probe_splits_the_estimated_yaw_by_the_target_jump():
    """benchmarks/probe_target.py's by_target_jump: a box (2-fold) whose target sits 0.05 rad from a jump, estimated
    turned by π, is wrong by π but right up to the symmetry; one far from a jump, estimated exactly, is right."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import probe_target
    finally:
        sys.path.pop(0)
    from scipy.spatial.transform import Rotation

    from dqpipe.task import CONTINUOUS

    def features(yaw: float, xyz=(0.5, 0.0, 0.1)) -> np.ndarray:
        # A top-down grasp (x down the table normal's opposite) turned about z: position, two rotation columns.
        rotation = (Rotation.from_euler("z", yaw) * Rotation.from_euler("y", np.pi)).as_matrix()
        return np.concatenate([xyz, rotation[:, 0], rotation[:, 1]])

    reference = np.pi  # the TCP's yaw at reset (its +x axis is the features' yaw + π): a 2-fold target jumps at ±π/2
    near, far = np.pi / 2 - 0.05, 0.3
    target = np.stack([features(near)] * 2 + [features(far)] * 2 + [features(far)] * 2 + [features(1.0)] * 2)
    estimate = np.stack([features(near + np.pi)] * 2 + [features(far)] * 2 + [features(far + 0.2)] * 2
                        + [features(2.0)] * 2)
    data = {"target": target, "step": np.array([39, 38] * 4), "object": np.array([0, 0, 0, 0, 1, 1, 2, 2])}
    split = probe_target.by_target_jump(estimate, data, [2, 1, CONTINUOUS], reference, max_steps=40)
    assert split["near_a_jump"]["frames"] == 2
    assert split["near_a_jump"]["angle_error_rad"] == pytest.approx(np.pi, abs=1e-3)
    assert split["near_a_jump"]["angle_error_equivalent_rad"] == pytest.approx(0.0, abs=1e-3)
    assert split["far_from_a_jump"]["angle_error_rad"] == pytest.approx(0.0, abs=1e-3)
    assert split["one_grasp_yaw"]["angle_error_equivalent_rad"] == pytest.approx(0.2, abs=1e-3)
    assert split["round_footprint"]["angle_error_rad"] == pytest.approx(1.0, abs=1e-3)
    assert split["round_footprint"]["angle_error_equivalent_rad"] == pytest.approx(0.0, abs=1e-3)


def test_a_benchmark_given_bad_params_prints_one_line_not_a_traceback():
    """Benchmarks validate their params like the stages do: one ``error:`` line naming the fix, exit 2."""
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "probe_target.py"), "--set", "objects.train=[025_mug]"],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    [line] = [line for line in result.stderr.splitlines() if not line.startswith("pybullet build time")]  # its banner
    assert line.startswith("error: objects.pretrain=") and "objects.train" in line


@pytest.mark.parametrize("benchmark", ["ladder_state_sac.py", "ladder_baselines.py"])
def test_a_benchmark_refuses_an_out_file_it_could_not_write_before_it_runs(benchmark, tmp_path):
    """Regression: an ``--out`` in a folder that does not exist ended a run of minutes in a FileNotFoundError
    traceback, its JSON lost; now one line, exit 2, before any env is built."""
    (tmp_path / "a-folder").mkdir()
    for out, message in ((tmp_path / "missing" / "run.json", "does not exist: create it or give another path"),
                         (tmp_path / "a-folder", "is a directory: give a file name")):
        result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / benchmark), "--out", str(out)],
                                capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
        [line] = [line for line in result.stderr.splitlines() if not line.startswith("pybullet build time")]
        assert line.startswith(f"error: --out {out}") and message in line, line


@pytest.mark.parametrize("arguments, message", [
    (["--save", "{tmp}/missing/model.zip"], "error: --save {tmp}/missing/model.zip: the folder {tmp}/missing does not exist"),
    (["--ent-coef", "bogus"], "argument --ent-coef: 'bogus': give auto, auto_<initial α> or α"),
])
def test_the_state_ladder_refuses_a_bad_save_path_or_entropy_coefficient_before_it_runs(arguments, message, tmp_path):
    """Regressions: ``--save`` was first tried after the training (a NotADirectoryError traceback, and the --out JSON,
    written after it, lost); ``--ent-coef bogus`` reached SB3's float() in a ValueError traceback."""
    arguments = [a.format(tmp=tmp_path) for a in arguments]
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "ladder_state_sac.py"), *arguments],
                            capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert message.format(tmp=tmp_path) in result.stderr


@pytest.mark.parametrize("command", [["euler_seam.py", "--episodes", "0", "--runs"], ["target_switch.py"],
                                     ["grasp_falls.py"]])
def test_a_benchmark_of_run_folders_refuses_a_folder_that_is_no_finished_run(command, tmp_path):
    """``dqpipe.tables.read_run_episodes``: a folder without ``metrics/eval_episodes.csv`` is one line naming the fix.
    Regressions: ``euler_seam.py --runs`` skipped it in silence (its JSON read as if the run had been counted), and
    ``target_switch.py`` died of a FileNotFoundError traceback."""
    (tmp_path / "dq-s1").mkdir()
    script, *options = command
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *options, str(tmp_path / "dq-s1")],
                            capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    [line] = [line for line in result.stderr.splitlines() if not line.startswith("pybullet build time")]
    assert line.startswith(f"error: {tmp_path / 'dq-s1' / 'metrics' / 'eval_episodes.csv'} not found: pass folders "
                           "of finished runs"), line


def test_grasp_falls_counts_objects_off_the_table_by_whether_the_hand_had_them(tmp_path):
    """A run folder's evaluation rows: one lifted, one pushed off the table, one squeezed out after a grip of
    two fingers, one that sank 1 cm; the run's own ``evaluate.grasp.min_fingers`` (3) decides what a grip is."""
    run = tmp_path / "dq-s1"
    (run / "metrics").mkdir(parents=True)
    columns = ["policy", "object_id", "grasp_success", "grasp_fingers_in_contact_after_close", "grasp_lift_m"]
    rows = [("oracle", "005_tomato_soup_can", "True", 3, 0.30), ("blind", "061_foam_brick", "False", 0, -41.9),
            ("agent", "011_banana", "False", 3, -16.3), ("agent", "011_banana", "False", 2, -20.0),
            ("agent", "061_foam_brick", "False", 1, -0.01)]
    (run / "metrics" / "eval_episodes.csv").write_text(
        "\n".join([",".join(columns)] + [",".join(map(str, r)) for r in rows]) + "\n")
    (run / "params.yaml").write_text("evaluate:\n  grasp:\n    min_fingers: 3\n")
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "grasp_falls.py"), str(run)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    counts = report["runs"]["dq-s1"]
    assert (counts["episodes"], counts["fell_off_table"], counts["gripped_then_fell"], counts["pushed_off"]) == (5, 3, 1, 2)
    assert counts["by_policy"] == {"agent": 2, "blind": 1} and counts["gripped_then_fell_by_object"] == {"011_banana": 1}
    assert counts["lowest_lift_m"] == -41.9 and report["total"]["fell_off_table"] == 3
    missing = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "grasp_falls.py"), str(tmp_path)],
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    assert missing.stderr.strip().splitlines()[-1].startswith("error: ") and "not found" in missing.stderr


@pytest.mark.slow
def test_episode_independence_compares_episodes_in_order_with_each_alone(scene_assets):
    """Two evaluation episodes, with random actions and with the oracle and its grasp, and two drawn as training
    draws them: the same results in one env in order as each in a fresh env (before session 28 the episode after a
    grasp differed, and about one reach episode in 100-200: benchmarks/RESULTS.md)."""
    objects = ",".join(scene_assets.object_ids)
    command = [sys.executable, str(ROOT / "benchmarks" / "episode_independence.py"), "--episodes", "2",
               "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest),
               "--set", f"objects.pretrain={scene_assets.object_ids[0]}", f"objects.train=[{objects}]", "objects.held_out=[]",
               "scene.camera_resolution=32", "env.max_steps=6"]
    reach = subprocess.run([*command, "--no-grasp", "--policy", "random"], capture_output=True, text=True, timeout=600,
                           cwd=ROOT)
    assert reach.returncode == 0, reach.stderr[-2000:]
    report = json.loads(reach.stdout)
    assert report["episodes"] == 2 and not report["grasp"] and report["policy"] == "random"
    assert report["episodes_that_differ"] == 0 and set(report["largest_difference"].values()) == {0.0}
    grasp = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert grasp.returncode == 0, grasp.stderr[-2000:]
    report = json.loads(grasp.stdout)
    assert report["grasp"] and {"grasp_lift_m", "grasp_success"} <= set(report["largest_difference"])
    assert report["episodes_that_differ"] == 0  # each episode in a world of its own
    # Episodes drawn as training draws them, each replayed in a fresh env from its draw state (a resume's case).
    training = subprocess.run([*command, "--draws", "training", "--policy", "random"], capture_output=True, text=True,
                              timeout=600, cwd=ROOT)
    assert training.returncode == 0, training.stderr[-2000:]
    report = json.loads(training.stdout)
    assert (report["draws"], report["episodes"], report["grasp"]) == ("training", 2, False)
    assert report["episodes_that_differ"] == 0 and set(report["largest_difference"].values()) == {0.0}


def test_evaluation_workers_prints_json_with_both_worker_counts_on_the_same_rows(scene_assets):
    """An untrained agent on two episodes per list (the fewest the camera check takes), with one worker and with two: the JSON alone on stdout (the
    stage's progress lines go elsewhere), the same rows in both."""
    objects = ",".join(scene_assets.object_ids)
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "evaluation_workers.py"), "--rounds", "1",
         "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest),
         "--set", f"objects.pretrain={scene_assets.object_ids[0]}", f"objects.train=[{objects}]", "objects.held_out=[]",
         "scene.camera_resolution=32", "env.max_steps=4", "evaluate.episodes=2", "evaluate.blind_episodes=2"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    assert report["rows"] == 10 and report["workers"] == {"one": 1, "several": 2} and report["rows_identical"] is True
    assert all(len(seconds) == 1 and seconds[0] > 0 for seconds in report["seconds"].values())


def test_bench_snapshots_prints_json_with_the_same_frames_for_one_and_two_workers(scene_assets):
    """Three posed scenes of the test scene, rendered by one worker and by two: the JSON alone on stdout, the
    same frames in both."""
    objects = ",".join(scene_assets.object_ids)
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_snapshots.py"), "--scenes", "3", "--rounds", "1",
         "--scenes-per-chunk", "1",
         "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest),
         "--set", f"objects.pretrain={scene_assets.object_ids[0]}", f"objects.train=[{objects}]", "objects.held_out=[]",
         "scene.camera_resolution=24", "sac.aux_snapshot_frames=2"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    assert report["scenes"] == 3 and 1 <= report["frames"] <= 6 and report["scenes_per_chunk"] == 1
    assert report["workers"] == {"one": 1, "several": 2} and report["frames_identical"] is True
    assert all(len(seconds) == 1 and seconds[0] > 0 for seconds in report["seconds"].values())


def test_the_state_ladder_on_the_footprint_splits_its_validation_by_the_home_target_s_jumps(scene_assets, tmp_path):
    """``ladder_state_sac.py --footprint``: SAC on the state the cameras show (the footprint up to its symmetry, no
    target pose), here with the nearest symmetric target, validated near a jump of the home target and elsewhere."""
    symmetric_target = "nearest"
    objects = ",".join(scene_assets.object_ids)
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "ladder_state_sac.py"), "--footprint", "--near-jump", "--steps", "60",
         "--eval-every", "60", "--learning-starts", "20", "--out", str(tmp_path / "run.json"),
         "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest),
         "--set", f"env.symmetric_target={symmetric_target}", f"objects.train=[{objects}]", "objects.held_out=[]",
         f"objects.pretrain={scene_assets.object_ids[0]}", "env.max_steps=6", "evaluate.episodes=6"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout[result.stdout.index("{\n"):])
    assert report["footprint"] is True and report["symmetric_target"] == symmetric_target
    final = report["validation"][-1]
    assert final["near_jump"]["episodes"] + final["elsewhere"]["episodes"] == 6
    assert 0 <= final["angle_error_equivalent_rad"] <= np.pi
    # The two-fold foam brick's episodes, turned to the jump (the can's round footprint never jumps).
    assert final["turned_near_jump"]["episodes"] == 3
    # Its table, from the JSON file alone: the run's row and the mean over its one seed.
    table = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "ladder_table.py"), str(tmp_path / "run.json")],
                           capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert table.returncode == 0, table.stderr
    rows = [line for line in table.stdout.splitlines() if line.startswith("| nearest") or line.startswith("| **nearest")]
    assert len(rows) == 2 and f"{final['angle_error_equivalent_rad']:.3f}" in rows[0]


def test_ladder_baselines_run_the_evaluate_stage_s_baselines_on_the_ladder_s_episodes(scene_assets, base_params,
                                                                                     tmp_path):
    """``ladder_baselines.py``: do nothing, blind and the oracle on the ladder's validation episodes, the blind pose
    the evaluate stage's; ``ladder_table.py --baselines`` refuses a file of the wrong kind or of other episodes."""
    import dataclasses

    from dqpipe.evaluate import blind_fixed_pose

    objects = scene_assets.object_ids
    out = tmp_path / "baselines.json"
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "ladder_baselines.py"), "--out", str(out),
         "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest),
         "--set", f"objects.train=[{','.join(objects)}]", "objects.held_out=[]", f"objects.pretrain={objects[0]}",
         "evaluate.episodes=3", "evaluate.blind_episodes=4"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["episodes"] == 3 and report["objects"] == list(objects)
    baselines = report["baselines"]
    assert baselines["oracle"]["linear_error_m"] < 0.02 < baselines["do_nothing"]["linear_error_m"]
    params = dataclasses.replace(base_params, objects=dataclasses.replace(
        base_params.objects, train=objects, held_out=(), pretrain=objects[:1]),
        evaluate=dataclasses.replace(base_params.evaluate, episodes=3, blind_episodes=4))
    position, quat = blind_fixed_pose(params, scene_dir=scene_assets.scene_dir,
                                      objects_manifest=scene_assets.objects_manifest)
    assert report["blind_pose"] == {"position_m": position.tolist(), "quat_xyzw": quat.tolist()}

    def ladder_table(*arguments):
        return subprocess.run([sys.executable, str(ROOT / "benchmarks" / "ladder_table.py"), *map(str, arguments)],
                              capture_output=True, text=True, timeout=120, cwd=ROOT)

    committed = ROOT / "results" / "euler-seam-ladder" / "dq-s1.json"  # 50 episodes
    for arguments, message in (((out,), "not ladder_state_sac.py output"),
                               (("--baselines", committed, committed), "not ladder_baselines.py output"),
                               (("--baselines", out, committed), "different episode counts [3, 50]"),
                               (("--by", "reward", "--compare", "dq", committed), "--compare takes A:B pairs"),
                               (("--by", "reward", "--compare", "dq:euler", committed), "needs two seeds or more"),
                               (("--baselines", tmp_path / "missing.json", committed), "no such file or directory"),
                               ((ROOT / "README.md",), "is not JSON")):
        refused = ladder_table(*arguments)
        assert refused.returncode == 2 and message in refused.stderr and len(refused.stderr.splitlines()) == 1, \
            refused.stderr


@pytest.mark.parametrize("folder", ["euler-seam-ladder", "euler-seam-ladder-eq9"])
def test_the_euler_seam_ladder_table_is_the_one_its_json_files_make(folder):
    """``results/<folder>/table.md`` is written by ``ladder_table.py`` from the folder's files, never by hand: the
    runs, DQ against both Euler measures, then the baselines on the same 50 episodes."""
    folder = ROOT / "results" / folder
    table = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "ladder_table.py"), "--by", "reward", "--baselines",
         str(folder / "baselines.json"), "--compare", "dq:euler_wrapped", "--compare", "dq:euler",
         *map(str, sorted(folder.glob("*-s*.json")))],
        capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert table.returncode == 0, table.stderr
    assert table.stdout == (folder / "table.md").read_text()
    assert "| *scripted oracle* |" in table.stdout


def test_euler_seam_counts_target_poses_that_the_raw_euler_angle_reads_as_2pi(scene_assets, tmp_path):
    """The committed runs' rows and two oracle episodes in the env: every count within its total, and the seam
    itself, a tool a hair either side of roll π, read ~2π by the raw Euler angle and ~0 once wrapped."""
    from scipy.spatial.transform import Rotation

    from dqpipe.euler import euler_distance, wrapped_euler_distance

    a, b = (Rotation.from_euler("xyz", [np.pi - 1e-3, 0, 0]).as_quat(), Rotation.from_euler("xyz", [-np.pi + 1e-3, 0, 0]).as_quat())
    assert euler_distance(a, b) == pytest.approx(2 * np.pi - 2e-3) and wrapped_euler_distance(a, b) == pytest.approx(2e-3)
    run = tmp_path / "run" / "metrics"
    run.mkdir(parents=True)
    header = "policy,split,angle_error_rad,euler_error_rad\n"
    (run / "eval_episodes.csv").write_text(header + "oracle,train,0.0,6.28\noracle,train,0.0,0.0\noracle,held_out,0,6.28\n"
                                           "agent,train,0.5,0.5\n")
    objects = ",".join(scene_assets.object_ids)
    result = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "euler_seam.py"), "--runs", str(tmp_path / "run"), "--episodes", "2",
         "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest),
         "--set", f"objects.pretrain={scene_assets.object_ids[0]}", f"objects.train=[{objects}]", "objects.held_out=[]",
         "scene.camera_resolution=32", "env.max_steps=6"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    oracle = report["finished_runs"]["run"]["oracle"]
    assert (oracle["episodes"], oracle["at_target"], oracle["at_target_reading_above_pi"]) == (2, 2, 1)  # train only
    assert report["finished_runs"]["run"]["agent"]["at_target"] == 0
    steps = report["oracle_in_the_env"]
    assert steps["steps"] == 12
    assert steps["steps_at_target_reading_above_pi"] <= steps["steps_at_target"] <= steps["steps"]
    assert steps["steps_punished_raw_but_rewarded_wrapped"] <= min(steps["steps_punished_raw"], steps["steps_rewarded_wrapped"])


def test_bench_object_loads_prints_the_first_and_second_loads_of_every_object(scene_assets):
    """The test scene's objects (converted with params.yaml's texture budget): the JSON alone on stdout, every
    object loaded twice, the texture sizes as the manifest records them."""
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_object_loads.py"),
                             "--objects-manifest", str(scene_assets.objects_manifest)],
                            capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    manifest = json.loads(scene_assets.objects_manifest.read_text())
    assert report["objects"] == len(scene_assets.object_ids) == len(manifest["objects"])
    assert report["render_texture_sizes_px"] == sorted(map(list, {tuple(e["render_texture_px"]) for e in manifest["objects"].values()}))
    assert report["first_load_ms"]["total"] >= report["first_load_ms"]["median"] > 0
    assert report["second_load_ms"]["median"] > 0 and report["max_rss_mb"] > 0


def test_finger_reach_measures_every_finger_link_and_finds_the_floor_above_the_fingertips(scene_assets):
    """The JSON alone on stdout: twelve links (three fingers, four phalanges each), the distal ones reaching
    furthest and, with params.yaml's floor, short of it (tests/test_env.py drives the hand to that floor)."""
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "finger_reach.py"),
                             "--scene-dir", str(scene_assets.scene_dir),
                             "--objects-manifest", str(scene_assets.objects_manifest)],
                            capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    reach = report["reach_below_tcp_mm_by_link"]
    assert len(reach) == 12
    assert report["max_reach_below_tcp_mm"] == max(reach[name] for name in reach if name.endswith("link_3")) > 0
    assert report["max_reach_below_tcp_mm"] < report["min_tcp_height_mm"] < report["tcp_height_above_table_mm"]


def test_grasp_baselines_prints_each_split_s_blind_and_oracle_grasps_with_their_intervals(scene_assets):
    """The JSON alone on stdout; a split without objects (here the held-out one) is left out, not an error."""
    ids = ",".join(scene_assets.object_ids)
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "grasp_baselines.py"), "--episodes", "2",
                             "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest),
                             "--set", f"objects.pretrain={scene_assets.object_ids[0]}", f"objects.train=[{ids}]",
                             "objects.held_out=[]", "evaluate.blind_episodes=4"],
                            capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    assert list(report["splits"]) == ["train"]
    for summary in report["splits"]["train"].values():
        assert summary["episodes"] == 2 and len(summary["successes"]) == 2
        low, high = summary["wilson95"]
        assert 0.0 <= low <= summary["grasp_success"] <= high <= 1.0
    assert report["splits"]["train"]["oracle"]["off_the_table"] == 0


def test_grasp_baselines_count_the_reaches_that_touched_the_object_and_the_grasps_after_them():
    import importlib.util
    spec = importlib.util.spec_from_file_location("grasp_baselines", ROOT / "benchmarks" / "grasp_baselines.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    rows = [{"grasp_success": success, "grasp_lift_m": lift, "object_contacts": touches}
            for success, lift, touches in ((True, 0.1, 0), (True, 0.1, 4), (False, -0.72, 1), (False, 0.0, 0))]
    summary = module.grasp_summary(rows, drop_m=0.5)
    assert (summary["reach_touched_object"], summary["grasp_successes_after_a_touch"], summary["off_the_table"]) == (2, 1, 1)
    assert summary["grasp_success"] == 0.5 and summary["successes"] == [1, 1, 0, 0]
