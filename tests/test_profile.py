"""The CI profile only changes values of params that exist: same stages, same code paths."""

import shutil
from pathlib import Path

import pytest
import yaml

from dqpipe.config import load_params
from dqpipe.errors import ConfigError
from dqpipe.profile import apply_profile, main, params_with

ROOT = Path(__file__).resolve().parents[1]


def leaf_keys(data, prefix=""):
    for key, value in data.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from leaf_keys(value, path + ".")
        else:
            yield path


@pytest.fixture
def params_copy(tmp_path):
    target = tmp_path / "params.yaml"
    shutil.copy(ROOT / "params.yaml", target)
    return target


def test_ci_profile_changes_only_existing_params(params_copy):
    before = yaml.safe_load(params_copy.read_text())
    apply_profile(ROOT / "profiles" / "ci.yaml", params_copy, ["seed=7"])
    after = yaml.safe_load(params_copy.read_text())
    assert set(leaf_keys(before)) == set(leaf_keys(after))
    params = load_params(params_copy)
    assert params.seed == 7
    assert len(params.objects.train) == 2
    assert "# every random source" in params_copy.read_text()  # comments survive


def test_profile_refuses_new_keys_and_bad_values(params_copy, tmp_path):
    original = params_copy.read_text()
    with pytest.raises(ConfigError, match="not in params.yaml"):
        apply_profile(ROOT / "profiles" / "ci.yaml", params_copy, ["env.new_knob=1"])
    with pytest.raises(ConfigError, match="use one of dq, euler"):
        apply_profile(ROOT / "profiles" / "ci.yaml", params_copy, ["reward=typo"])
    assert params_copy.read_text() == original  # nothing half-written


def test_cli_reports_one_line(params_copy, capsys):
    assert main(["nope", "--params", str(params_copy), "--profiles", str(ROOT / "profiles")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


@pytest.mark.parametrize("profile", sorted(p.stem for p in (ROOT / "profiles").glob("*.yaml")))
def test_every_profile_changes_only_existing_params(params_copy, profile):
    before = set(leaf_keys(yaml.safe_load(params_copy.read_text())))
    apply_profile(ROOT / "profiles" / f"{profile}.yaml", params_copy)
    assert set(leaf_keys(yaml.safe_load(params_copy.read_text()))) == before
    load_params(params_copy)


def test_profiles_stack_and_one_set_takes_several_assignments(params_copy):
    """`profile short learn --set A=x B=y` (the README's form): both profiles, then both assignments."""
    assert main(["short", "learn", "--params", str(params_copy), "--profiles", str(ROOT / "profiles"),
                 "--set", "seed=3", "reward=euler"]) == 0
    params = load_params(params_copy)
    assert params.pretrain.steps == 12000 and params.reward_form == "progress" and params.sac.encoder == "aux_only"
    assert params.sac.aux_frame == "tcp"
    assert params.objects.pretrain == params.objects.train  # the learning profile pre-trains on the whole subset
    assert params.seed == 3 and params.reward == "euler"


def test_params_with_applies_assignments_and_leaves_the_file(params_copy):
    """The benchmarks' `--set`: the overridden params, validated, params.yaml untouched."""
    original = params_copy.read_text()
    params = params_with(params_copy, ["scene.camera_resolution=128", "sac.encoder=aux_only"])
    assert params.scene.camera_resolution == 128 and params.sac.encoder == "aux_only"
    assert params_with(params_copy) == load_params(params_copy)
    with pytest.raises(ConfigError, match="not in params.yaml"):
        params_with(params_copy, ["scene.new_knob=1"])
    with pytest.raises(ConfigError, match="use one of dq, euler"):
        params_with(params_copy, ["reward=typo"])
    assert params_copy.read_text() == original
