"""End to end: CI's shortened pipeline (.ci/shortened-pipeline: the CI profile through real `dvc exp run`, dq and
euler) and its experiment sharing between two clones (.ci/exp-sharing), in a copy of this checkout."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dqpipe.outputs import problems

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("fetch", "convert", "scene", "pretrain", "finetune", "evaluate", "report")


def copy_checkout(destination: Path) -> None:
    """This checkout's files as they are (tracked and new, not ignored), committed in a repository of their own."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                            capture_output=True, text=True, check=True).stdout
    for name in filter(None, listed.split("\0")):
        if (ROOT / name).is_file():
            (destination / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, destination / name)
    for command in (["git", "init", "-q"], ["git", "add", "-A"],
                    ["git", "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "the checkout under test"]):
        subprocess.run(command, cwd=destination, capture_output=True, check=True)


@pytest.mark.slow
def test_shortened_pipeline_runs_every_stage_then_shares_its_experiments_between_two_clones(asset_mirror, tmp_path):
    if os.environ.get("DQPIPE_PIPELINE_AFTER_TESTS"):
        pytest.skip("CI runs .ci/shortened-pipeline and .ci/exp-sharing itself, after the tests (.ci/run)")
    repo = tmp_path / "repo"
    copy_checkout(repo)
    # The copy's own code (not the editable install's), against the mirror wherever it lies.
    env = {**os.environ, "PYTHONPATH": str(repo / "src"), "DQPIPE_ASSET_MIRROR": str(asset_mirror),
           "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    pipeline = subprocess.run(["bash", ".ci/shortened-pipeline"], cwd=repo, env=env, capture_output=True, text=True,
                              timeout=900)
    log = pipeline.stdout + pipeline.stderr
    assert pipeline.returncode == 0, log[-4000:]
    dq_run, euler_run = log.split("Ran experiment(s): ci-dq", 1)
    assert [stage for stage in STAGES if f"Running stage '{stage}'" in dq_run] == list(STAGES)
    # The baseline changes the reward alone: the asset stages stay cached, the training stages re-run.
    assert not re.search(r"Running stage '(fetch|convert|scene)'", euler_run)
    assert "Running stage 'pretrain'" in euler_run and "Ran experiment(s): ci-euler" in euler_run
    assert problems(repo) == []
    status = subprocess.run(["dvc", "status"], cwd=repo, env=env, capture_output=True, text=True)
    assert status.returncode == 0 and status.stdout.strip() == "Data and pipelines are up to date.", status.stdout
    sharing = subprocess.run(["bash", ".ci/exp-sharing"], cwd=repo, env=env, capture_output=True, text=True,
                             timeout=600)
    assert sharing.returncode == 0, (sharing.stdout + sharing.stderr)[-4000:]
    assert "the same aggregate report" in sharing.stdout
