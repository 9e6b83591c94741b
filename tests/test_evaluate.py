"""Evaluation: fixed episode lists, documented metrics keys, and the grasp check's two verdicts."""

import csv
import dataclasses

import numpy as np
import pytest

from dqpipe.env import ReachEnv
from dqpipe.evaluate import evaluate_agent, oracle_policy, run_episode
from dqpipe.stats import interval
from dqpipe.learn.train import RunPaths, TrainingRun
from dqpipe.manipulation import grasp_and_carry_home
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
        finetune=dataclasses.replace(p.finetune, steps=24, eval_every=24, eval_episodes=2),
        evaluate=dataclasses.replace(p.evaluate, episodes=4),
        objects=dataclasses.replace(p.objects, held_out=()),
    )
    root = tmp_path_factory.mktemp("evaluate")
    TrainingRun(params, "finetune", RunPaths(root / "run", root / "metrics"), scene_dir=scene_assets.scene_dir,
                objects_manifest=scene_assets.objects_manifest, progress_bar=False).run()
    return params, root / "run" / "best_model.zip"


def test_evaluation_writes_every_documented_key(tiny_model, scene_assets, tmp_path):
    params, model = tiny_model
    # The held-out split uses one of the scene's objects under another role.
    params = dataclasses.replace(params, objects=dataclasses.replace(params.objects, train=("061_foam_brick",), pretrain="061_foam_brick", held_out=("005_tomato_soup_can",)))
    metrics, per_object, rows = evaluate_agent(params, model, scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest)
    assert metrics["episodes"] == 4
    # Regression: top-level copies of the params' names made `dvc exp show` rename the param columns
    # (params.yaml:reward), so `--keep '^reward$'` hid them.
    top_level_params = set(dataclasses.asdict(params))
    assert not set(metrics) & top_level_params
    assert metrics["run"]["reward"] == params.reward and metrics["run"]["seed"] == params.seed
    for section in (metrics, metrics["held_out"], metrics["oracle"], metrics["held_out"]["oracle"]):
        assert np.isfinite(section["reach"]["linear_error_m"]["mean"])
        assert np.isfinite(section["reach"]["angle_error_rad"]["mean"])
        assert 0.0 <= section["reach"]["success_20mm"] <= 1.0
        assert 0.0 <= section["grasp"]["success_rate"] <= 1.0
        assert {"mean", "ci95_low", "ci95_high", "std", "n"} <= set(section["reach"]["linear_error_m"])
    assert set(per_object["train"]["agent"]) == {"061_foam_brick"}
    assert set(per_object["held_out"]["oracle"]) == {"005_tomato_soup_can"}
    assert per_object["train"]["agent"]["061_foam_brick"]["episodes"] == 4
    assert len(rows) == 2 * 2 * 4  # (agent, oracle) × (train, held_out) × episodes
    path = tmp_path / "eval_episodes.csv"
    write_rows_csv(path, rows)
    with path.open() as handle:
        table = list(csv.DictReader(handle))
    assert {"policy", "split", "episode_seed", "object_id", "linear_error_m", "angle_error_rad", "euler_error_rad",
            "success_20mm", "grasp_success"} <= set(table[0])
    # The oracle is the reference: on the same episodes it is at least as close as this tiny agent.
    assert metrics["oracle"]["reach"]["linear_error_m"]["mean"] <= metrics["reach"]["linear_error_m"]["mean"]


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


def test_grasp_after_a_scripted_reach_succeeds(env):
    row = run_episode(env, oracle_policy, EpisodeSpec("005_tomato_soup_can", (0.05, -0.5), 0.7), grasp=True)
    assert row["linear_error_m"] < 0.005
    assert row["grasp_success"] and row["grasp_fingers_in_contact"] >= 2 and row["grasp_lift_m"] > 0.05


def test_grasp_of_an_untouched_object_fails(env):
    env.reset(seed=0, options={"episode": EpisodeSpec("005_tomato_soup_can", (0.1, -0.6), 0.0)})
    outcome = grasp_and_carry_home(env)  # the TCP is still at home, far above the can
    assert not outcome["success"] and outcome["fingers_in_contact"] == 0 and abs(outcome["lift_m"]) < 0.01


def test_interval():
    summary = interval([1.0, 2.0, 3.0])
    assert summary["mean"] == 2.0 and summary["std"] == 1.0
    assert summary["ci95_high"] - 2.0 == pytest.approx(4.302653 / np.sqrt(3), rel=1e-5)
