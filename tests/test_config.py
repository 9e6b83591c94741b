"""Bad params fail once, at the edge, with a one-line message naming the valid values."""

import copy
from pathlib import Path

import pytest
import yaml

from dqpipe.config import load_params, params_from_dict
from dqpipe.errors import ConfigError
from dqpipe.learn.train import stage_settings

ROOT = Path(__file__).resolve().parents[1]
BASE = yaml.safe_load((ROOT / "params.yaml").read_text())


def with_change(path: str, value):
    data = copy.deepcopy(BASE)
    node = data
    *parents, leaf = path.split(".")
    for part in parents:
        node = node[part]
    node[leaf] = value
    return data


def test_repository_params_are_valid():
    params = load_params(ROOT / "params.yaml")
    assert params.reward in ("dq", "euler")
    assert set(params.objects.pretrain) <= set(params.objects.train)
    assert len(params.objects.train) >= 10


def test_pretrain_objects_are_one_id_or_a_list():
    train = tuple(BASE["objects"]["train"])
    assert params_from_dict(with_change("objects.pretrain", "025_mug")).objects.pretrain == ("025_mug",)
    every = params_from_dict(with_change("objects.pretrain", list(train)))
    assert every.objects.pretrain == train
    assert stage_settings(every, "pretrain")[0] == train


@pytest.mark.parametrize(
    "path, value, message",
    [
        ("reward", "typo", r"reward='typo' is not valid: use one of dq, euler"),
        ("seed", "one", r"seed must be an integer"),
        ("seed", 1.5, r"seed must be an integer"),
        ("seed", -1, r"seed=-1 must be >= 0"),
        ("pretrain.steps", -5, r"pretrain.steps=-5 must be > 0"),
        ("objects.train", ["002_master_chef_can", "999_nope"], r"unknown YCB object id '999_nope'.*valid ids are 002_master_chef_can"),
        ("objects.pretrain", "019_pitcher_base", r"must name objects that are also in objects.train"),
        ("objects.pretrain", ["002_master_chef_can", "019_pitcher_base"], r"must name objects that are also in objects.train"),
        ("objects.pretrain", [], r"must name objects that are also in objects.train"),
        ("env.action_space", "joints", r"use one of pose, position"),
        ("scene.light_meshes", "yes", r"must be true or false"),
        ("scene.table_size_m", [1.0, 2.0], r"list of 3 values"),
        ("finetune.warmup", "random", r"use one of policy, oracle"),
        ("finetune.warmup_steps", 100, r"finetune.warmup_steps=100 is below sac.batch_size=256 .*raise it"),
        ("evaluate.grasp.min_fingers", 4, r"evaluate.grasp.min_fingers=4 must be 1, 2 or 3 \(the hand has three fingers\)"),
        ("evaluate.grasp.lift_m", 0, r"evaluate.grasp.lift_m=0 must be > 0"),
        ("evaluate.grasp", {"min_fingers": 2}, r"missing parameter evaluate.grasp.close_seconds"),
    ],
)
def test_bad_values_are_refused_with_the_fix(path, value, message):
    with pytest.raises(ConfigError, match=message) as info:
        params_from_dict(with_change(path, value))
    assert "\n" not in str(info.value)


def test_unknown_and_missing_keys():
    data = copy.deepcopy(BASE)
    data["env"]["max_stepz"] = 3
    with pytest.raises(ConfigError, match=r"unknown parameter env.max_stepz: valid keys are max_steps"):
        params_from_dict(data)
    data = copy.deepcopy(BASE)
    del data["reward"]
    with pytest.raises(ConfigError, match=r"missing parameter reward"):
        params_from_dict(data)


def test_unreadable_params_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_params(tmp_path / "params.yaml")
    (tmp_path / "params.yaml").write_text("seed: [1\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_params(tmp_path / "params.yaml")


def test_encoder_pool_is_flatten_or_keypoints():
    assert params_from_dict(with_change("sac.encoder_pool", "keypoints")).sac.encoder_pool == "keypoints"
    with pytest.raises(ConfigError, match=r"use one of flatten, keypoints"):
        params_from_dict(with_change("sac.encoder_pool", "mean"))


def test_success_thresholds_must_include_the_success_radius():
    """Regression: -S evaluate.success_thresholds_m=[0.01,0.05] ran the whole evaluation, then a KeyError."""
    import yaml

    from dqpipe.config import params_from_dict

    data = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())
    data["evaluate"]["success_thresholds_m"] = [0.01, 0.05]
    with pytest.raises(ConfigError, match=r"must include 0.02 .*add it to the list"):
        params_from_dict(data)


def test_a_params_file_from_before_evaluate_grasp_means_the_grasp_it_ran():
    """Run folders and grid clones written before the grasp was a param still load, and mean the same grasp
    as the repository's params (so moving it into params.yaml changed no result)."""
    from dqpipe.config import GRASP_BEFORE_PARAMS

    data = copy.deepcopy(BASE)
    del data["evaluate"]["grasp"]
    assert params_from_dict(data).evaluate.grasp == GRASP_BEFORE_PARAMS
    assert load_params(ROOT / "params.yaml").evaluate.grasp == GRASP_BEFORE_PARAMS


def test_the_worker_count_is_a_top_level_param_and_the_old_place_says_where_it_went():
    """``workers`` counts the evaluation's episode processes and the training's posed-scene processes, so it left
    the evaluate section; a params file that still has it there gets one line naming the move."""
    assert params_from_dict(with_change("workers", 3)).workers == 3
    data = copy.deepcopy(BASE)
    del data["workers"]
    assert params_from_dict(data).workers == 0  # a params file from before it: one per CPU, as then
    data["evaluate"]["workers"] = 2
    with pytest.raises(ConfigError, match=r"evaluate.workers is now the top-level workers.*move it") as info:
        params_from_dict(data)
    assert "\n" not in str(info.value)
    with pytest.raises(ConfigError, match=r"workers=-1 must be >= 0"):
        params_from_dict(with_change("workers", -1))
