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
        # Regression: each was accepted. .inf passed every "> 0" check (a reward weight of inf paid NaN); a field
        # of view of 200 degrees was never read; one evaluation episode made the camera check feed it its own images.
        ("sac.learning_rate", float("inf"), r"sac.learning_rate must be a finite number, got inf"),
        ("reward_params.lambda_r", "1e400", r"reward_params.lambda_r must be a finite number, got '1e400'"),
        ("env.max_step_m", float("nan"), r"env.max_step_m must be a finite number, got nan"),
        ("scene.camera_fov_deg", 200.0, r"scene.camera_fov_deg=200.0 must be > 0 and < 180"),
        ("evaluate.episodes", 1, r"evaluate.episodes=1 must be >= 2 \(the camera check"),
        ("assets.objects", ["002_master_chef_can", "999_nope"], r"unknown YCB object id '999_nope' in assets.objects"),
        ("assets.objects", ["002_master_chef_can"], r"objects names 003_cracker_box, .*which assets.objects="
                                                     r"\['002_master_chef_can'\] leaves out .*: add it to assets.objects"),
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


def test_exponent_floats_that_pyyaml_reads_as_text_are_those_floats(tmp_path):
    """Regression: `learning_rate: 3e-4` (and DVC's own `-S sac.learning_rate=1e-5`, written `1e-05`) is text to
    PyYAML (YAML 1.1) and was refused as `must be a number, got '3e-4'`; YAML 1.2 and DVC read the float."""
    text = (ROOT / "params.yaml").read_text()
    text = text.replace("learning_rate: 0.0003", "learning_rate: 3e-4").replace("improvement_tolerance: 1.0e-4",
                                                                                 "improvement_tolerance: 1e-05")
    (tmp_path / "params.yaml").write_text(text)
    params = load_params(tmp_path / "params.yaml")
    assert params.sac.learning_rate == 3e-4 and params.reward_params.improvement_tolerance == 1e-5
    assert params_from_dict(with_change("evaluate.success_thresholds_m", ["1e-2", 0.02])).evaluate.success_thresholds_m == (0.01, 0.02)
    with pytest.raises(ConfigError, match=r"sac.learning_rate must be a number, got '3e-4x'"):
        params_from_dict(with_change("sac.learning_rate", "3e-4x"))
    with pytest.raises(ConfigError, match=r"sac.buffer_size must be an integer, got '1e5'"):
        params_from_dict(with_change("sac.buffer_size", "1e5"))  # an int param stays an integer


def test_an_empty_list_param_says_to_write_brackets():
    """Regression: `held_out:` with nothing after it (null) said `must be a list, got None`."""
    with pytest.raises(ConfigError, match=r"objects.held_out is empty \(null\): write \[\] for none") as info:
        params_from_dict(with_change("objects.held_out", None))
    assert "\n" not in str(info.value)
    assert params_from_dict(with_change("objects.held_out", [])).objects.held_out == ()


def test_number_keys_beside_text_keys_are_unknown_parameters():
    """Regression: `1: a` beside `foo: b` made sorted() raise TypeError."""
    with pytest.raises(ConfigError, match=r"unknown parameter 1: valid keys are seed"):
        params_from_dict({1: "a", "foo": "b"})
    data = copy.deepcopy(BASE)
    data["sac"][2] = "x"
    data["sac"]["typo"] = 1
    with pytest.raises(ConfigError, match=r"unknown parameter sac.2: valid keys are learning_rate"):
        params_from_dict(data)


@pytest.mark.parametrize("old, new, key", [
    ("seed: 1 ", "seed: 1\nseed: 2 ", "seed"),  # top level
    ("  gamma: 0.99\n", "  gamma: 0.99\n  gamma: 0.95\n", "gamma"),  # inside the sac section
])
def test_a_key_given_twice_is_refused_with_its_line(tmp_path, old, new, key):
    """Regression: PyYAML kept the last of two equal keys silently (the first looked set and did nothing)."""
    text = (ROOT / "params.yaml").read_text()
    assert text.count(old) == 1
    text = text.replace(old, new)
    path = tmp_path / "params.yaml"
    path.write_text(text)
    second = [i for i, line in enumerate(text.splitlines(), 1) if line.strip().startswith(f"{key}:")][1]
    with pytest.raises(ConfigError, match=rf"{path} line {second} repeats the key {key} .*delete one of them") as info:
        load_params(path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"sac.gamma": 1.5}, r"sac.gamma=1.5 must be > 0 and <= 1"),
        ({"sac.gamma": 0}, r"sac.gamma=0 must be > 0 and <= 1"),
        ({"sac.tau": 2.0}, r"sac.tau=2.0 must be > 0 and <= 1"),
        ({"env.min_tcp_height_m": 0.5}, r"env.min_tcp_height_m=0.5 must be below env.max_tcp_height_m=0.5 .*: lower"),
        ({"env.workspace_low_xy_m": [-0.35, -0.1]},
         r"env.workspace_low_xy_m=\[-0.35, -0.1\] must be below env.workspace_high_xy_m=\[0.35, -0.15\] in y: swap"),
        ({"scene.depth_near_m": 2.0}, r"scene.depth_near_m=2.0 must be below scene.depth_far_m=2.0 .*: swap them"),
        ({"scene.spawn_half_extent_m": [0.12, -0.1]}, r"scene.spawn_half_extent_m=\[0.12, -0.1\] must be >= 0"),
        ({"evaluate.success_thresholds_m": [-0.01, 0.02]}, r"evaluate.success_thresholds_m=\[-0.01, 0.02\] must be > 0"),
        ({"sac.learning_starts": 43500},
         r"sac.learning_starts=43500 leaves pre-training \(pretrain.steps=43500\) no update: lower it below pretrain.steps"),
        ({"finetune.warmup_steps": 16500}, r"finetune.warmup_steps=16500 leaves fine-tuning .* lower it below finetune.steps"),
        ({"sac.buffer_size": 255}, r"sac.buffer_size=255 is below sac.batch_size=256 .*: raise sac.buffer_size or lower"),
        ({"sac.buffer_size": 1, "sac.batch_size": 1, "finetune.warmup_steps": 1}, r"sac.buffer_size=1 must be >= 2"),
        ({"scene.ground_z_m": 0.71}, r"scene.ground_z_m=0.71 is above the table's underside .* = 0.7\): lower it"),
    ],
)
def test_ranges_are_refused_with_the_fix(changes, message):
    """Regression: each was accepted, then failed late (a camera's ValueError, the replay ring's) or trained
    nonsense (no update at all, a discount above 1, a goal box with its floor above its ceiling)."""
    data = copy.deepcopy(BASE)
    for path, value in changes.items():
        *parents, leaf = path.split(".")
        node = data
        for part in parents:
            node = node[part]
        node[leaf] = value
    with pytest.raises(ConfigError, match=message) as info:
        params_from_dict(data)
    assert "\n" not in str(info.value)


def test_range_bounds_themselves_are_valid():
    """The edges of each range are accepted: gamma and tau 1, no spawn spread, one update per stage."""
    data = copy.deepcopy(BASE)
    data["sac"].update(gamma=1.0, tau=1.0, learning_starts=43499, buffer_size=256)
    data["scene"]["spawn_half_extent_m"] = [0.0, 0.0]
    data["finetune"]["warmup_steps"] = 16499
    data["scene"]["ground_z_m"] = 0.7  # the table's underside on the ground
    params = params_from_dict(data)
    assert params.sac.gamma == 1.0 and params.sac.learning_starts == params.pretrain.steps - 1


def test_the_prepared_objects_are_the_catalogue_or_a_list_that_holds_every_chosen_one():
    """``assets.objects``: what fetch, convert and scene prepare, apart from the choice among them (``objects``), so
    that a new fine-tuning subset changes no asset and re-runs no pre-training."""
    from dqpipe.assets.catalogue import ycb_objects

    assert params_from_dict(BASE).assets.object_ids() == tuple(sorted(ycb_objects()))
    chosen = {"pretrain": "061_foam_brick", "train": ["061_foam_brick", "005_tomato_soup_can"], "held_out": []}
    params = params_from_dict(with_change("objects", chosen))
    assert params.assets.object_ids() == tuple(sorted(ycb_objects()))  # all: the catalogue whatever objects chooses
    listed = with_change("objects", chosen)
    listed["assets"]["objects"] = ["077_rubiks_cube", "061_foam_brick", "005_tomato_soup_can"]
    assert params_from_dict(listed).assets.object_ids() == ("005_tomato_soup_can", "061_foam_brick", "077_rubiks_cube")
