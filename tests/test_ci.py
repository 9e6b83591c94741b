"""The README's install and test commands are exactly the ones CI runs."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_block_after(heading: str) -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split(f"## {heading}\n", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [line for line in block.splitlines() if line.strip()]


def test_readme_install_and_test_commands_are_in_ci():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    install = readme_block_after("Install")
    tests = readme_block_after("Test")
    assert install == ['python -m pip install -c requirements.lock -e ".[test]"']
    assert tests == ["python -m pytest -q -n auto"]
    for command in install + tests:
        assert command in ci, f"{command!r} is in the README but not in .ci/run"


def test_lock_pins_torch_and_every_required_package():
    lock = {
        line.split("==")[0].lower().replace("_", "-"): line.split("==")[1]
        for line in (ROOT / "requirements.lock").read_text().splitlines()
        if "==" in line and not line.startswith("#")
    }
    assert lock["torch"] == "2.13.0"
    for name in ("pybullet", "stable-baselines3", "gymnasium", "dvc", "numpy", "opencv-python-headless", "pyarrow"):
        assert name in lock, f"{name} is not pinned in requirements.lock"


def test_ci_treats_no_tests_as_failure():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "set -euo pipefail" in ci
    assert 'if [ "$status" -ne 0 ]' in ci  # any non-zero pytest status, 5 included, fails CI


def test_ci_runs_the_shortened_pipeline_then_shares_its_experiments_between_two_clones():
    """CI's test command deselects nothing; the end-to-end test's two scripts (the shortened pipeline, then the
    multi-machine path: dvc exp push / pull through a Git and a DVC remote) run once, for real: in .ci/run after
    the tests, which tells the end-to-end test so."""
    ci = (ROOT / ".ci" / "run").read_text()
    [pytest_line] = [line for line in ci.splitlines() if "pytest" in line and not line.lstrip().startswith(("#", "echo"))]
    pytest_options = pytest_line.split("pytest", 1)[1]
    assert not re.search(r"\s(-m|-k|--deselect|--ignore)\b", pytest_options), pytest_line
    assert "export CI=1 DQPIPE_PIPELINE_AFTER_TESTS=1" in ci  # a missing mirror fails the scene tests, never skips
    assert ci.index(pytest_line) < ci.index("bash .ci/shortened-pipeline") < ci.index("bash .ci/exp-sharing")
    e2e = (ROOT / "tests" / "test_pipeline_e2e.py").read_text()
    assert 'os.environ.get("DQPIPE_PIPELINE_AFTER_TESTS")' in e2e
    assert e2e.index('"bash", ".ci/shortened-pipeline"') < e2e.index('"bash", ".ci/exp-sharing"')
    sharing = (ROOT / ".ci" / "exp-sharing").read_text()
    for command in ("dvc exp push", "dvc exp pull", "git clone", "python -m dqpipe.report aggregate", "diff "):
        assert command in sharing
