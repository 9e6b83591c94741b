"""The CI profile only changes values of params that exist: same stages, same code paths."""

import re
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


def _main(params, *args, profiles=ROOT / "profiles"):
    return main([*args, "--params", str(params), "--profiles", str(profiles)])


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
    return err


def test_a_set_value_that_is_not_yaml_is_one_line(params_copy, capsys):
    """Regression: `--set 'seed=[1'` raised yaml's parser error with its traceback."""
    original = params_copy.read_text()
    assert _main(params_copy, "--set", "seed=[1") == 2
    assert "--set seed=[1: '[1' is not valid YAML" in _one_error_line(capsys)
    assert params_copy.read_text() == original


@pytest.mark.parametrize("case, message", [
    ("params_not_yaml", r"params.yaml line 2 is not valid YAML: fix the syntax"),
    ("params_missing", r"missing.yaml not found: run from the repository root or pass --params"),
    ("params_key_twice", r"params.yaml line \d+ repeats the key seed \(YAML keeps only the last\): delete one of them"),
    ("profile_not_yaml", r"bad.yaml line 2 is not valid YAML: fix the syntax"),
    ("profile_a_list", r"profile .*bad.yaml must be a mapping of KEY: VALUE lines, got a list: write it as, e.g., seed: 2"),
])
def test_bad_files_are_one_line_naming_the_file(params_copy, tmp_path, capsys, case, message):
    """Regression: each of these raised a traceback (ruamel's parser or DuplicateKeyError, FileNotFoundError,
    PyYAML's parser, AttributeError on a list)."""
    profiles = tmp_path / "profiles"
    profiles.mkdir()
    (profiles / "bad.yaml").write_text({"profile_not_yaml": "seed: [1\n", "profile_a_list": "- seed\n"}.get(case, "seed: 2\n"))
    params = params_copy
    if case == "params_not_yaml":
        params.write_text("seed: [1\n")
    elif case == "params_missing":
        params = tmp_path / "missing.yaml"
    elif case == "params_key_twice":
        params.write_text(params.read_text() + "seed: 3\n")
    before = params.read_text() if params.exists() else None
    assert _main(params, "bad", profiles=profiles) == 2
    assert re.search(message, _one_error_line(capsys))
    assert (params.read_text() if params.exists() else None) == before
    if case == "params_key_twice":  # the stages' loader refuses it too
        with pytest.raises(ConfigError, match="repeats the key seed"):
            load_params(params)


@pytest.mark.parametrize("assignment, message", [
    ("seed.x=1", "--set seed.x: seed is a value, not a section: write --set seed=VALUE"),
    ("objects.train.0=025_mug",
     "--set objects.train.0: objects.train is a list, not a section: write --set 'objects.train=[a, b]'"),
    ("sac=1", "--set sac: sac is a section, not a value: write --set sac.KEY=VALUE"),
])
def test_a_set_into_a_value_or_a_list_names_the_form_to_write(params_copy, capsys, assignment, message):
    """Regression: these said `profile key ... is a mapping but params.yaml has a value there` (inverted, no fix)."""
    original = params_copy.read_text()
    assert _main(params_copy, "--set", assignment) == 2
    assert message in _one_error_line(capsys)
    assert params_copy.read_text() == original
    with pytest.raises(ConfigError, match=re.escape(message)):
        params_with(params_copy, [assignment])


def test_a_profile_section_over_a_value_names_the_profile(params_copy, tmp_path):
    profile = tmp_path / "odd.yaml"
    profile.write_text("seed:\n  x: 1\n")
    with pytest.raises(ConfigError, match=rf"profile {re.escape(str(profile))}: key seed: seed is a value, not a "
                                          r"section: write seed: VALUE"):
        apply_profile(profile, params_copy)


def test_an_exponent_float_set_is_written_as_the_float(params_copy):
    """`--set sac.learning_rate=3e-4` is text to PyYAML: written as 0.0003, which YAML 1.1, 1.2 and DVC all read."""
    assert _main(params_copy, "--set", "sac.learning_rate=3e-4") == 0
    assert "  learning_rate: 0.0003" in params_copy.read_text().splitlines()
    assert load_params(params_copy).sac.learning_rate == 3e-4
    assert params_with(params_copy, ["sac.learning_rate=1e-5"]).sac.learning_rate == 1e-5


def test_nothing_to_apply_is_a_usage_error(params_copy, capsys):
    """Regression: no profile and no --set said `applied the assignments` and exited 0."""
    original = params_copy.read_text()
    assert _main(params_copy) == 2
    captured = capsys.readouterr()
    assert "applied" not in captured.out
    assert captured.err.count("\n") == 1 and "name a profile" in captured.err and "--set KEY=VALUE" in captured.err
    assert params_copy.read_text() == original


@pytest.mark.parametrize("assignment, expected", [("objects.held_out=[]", []),
                                                  ("objects.held_out=[024_bowl]", ["024_bowl"])])
def test_a_set_into_a_params_file_dvc_rewrote_keeps_it_valid_yaml(params_copy, capsys, assignment, expected):
    """`dvc exp run -S` rewrites params.yaml with its lists indented 2. Regression: replacing a list there lost a line
    break ("convert: decomposition: vhacd"), and the validity check died in a ScannerError traceback."""
    text = params_copy.read_text()
    dvc_layout = text.replace("\n    - ", "\n  - ")
    assert dvc_layout != text
    params_copy.write_text(dvc_layout)
    assert main(["--params", str(params_copy), "--set", assignment]) == 0, capsys.readouterr().err
    edited = params_copy.read_text()
    assert load_params(params_copy).objects.held_out == tuple(expected)
    assert "# never trained on; evaluated separately" in edited  # comments kept
    assert yaml.safe_load(edited)["convert"] == yaml.safe_load(text)["convert"]
