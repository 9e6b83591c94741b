"""End to end: the shortened pipeline (CI profile) through real `dvc repro` in a copy of this checkout."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dqpipe.outputs import problems

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_shortened_pipeline_runs_every_stage_and_a_second_repro_does_nothing(asset_mirror, tmp_path):
    repo = tmp_path / "repo"
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    for name in filter(None, files.split("\0")):
        if (ROOT / name).is_file():
            (repo / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, repo / name)
    env = {**os.environ, "PYTHONPATH": str(repo / "src"), "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    run = lambda *args: subprocess.run(args, cwd=repo, env=env, capture_output=True, text=True, timeout=600)  # noqa: E731
    for command in (["git", "init", "-q"], ["git", "add", "-A"], ["git", "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "copy"]):
        assert run(*command).returncode == 0
    applied = run(sys.executable, "-m", "dqpipe.profile", "ci",
                  "--set", f"assets.ycb_base_url={(asset_mirror / 'ycb').as_uri()}",
                  "--set", f"assets.robotiq_base_url={(asset_mirror / 'robotiq').as_uri()}")
    assert applied.returncode == 0, applied.stderr
    first = run("dvc", "repro")
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    for stage in ("fetch", "convert", "scene", "pretrain", "finetune", "evaluate", "report"):
        assert f"Running stage '{stage}'" in first.stdout
    assert problems(repo) == []
    second = run("dvc", "repro")
    assert second.returncode == 0 and "Running stage" not in second.stdout
    # Byte-compiling the package (any import under another interpreter does it) is not an input change.
    assert run(sys.executable, "-m", "compileall", "-q", "src/dqpipe").returncode == 0
    assert any((repo / "src" / "dqpipe" / "sim").glob("__pycache__/*.pyc"))
    status = run("dvc", "status")
    assert status.returncode == 0 and status.stdout.strip() == "Data and pipelines are up to date.", status.stdout
