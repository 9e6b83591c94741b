"""The run scripts' list handling (scripts/grid-run), without training: a bad budget fails each run at once."""

import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from dqpipe.learn.policy import bf16_supported

ROOT = Path(__file__).resolve().parents[1]


def test_grid_run_starts_one_run_per_line_even_with_trailing_blanks():
    """A list line ending in a blank (scripts/short-ablation's empty overrides) once made xargs -L glue it to the
    next line, so two runs started as one with the next run's name taken for a profile."""
    # Names clone-run refuses at once (a '+'), so that each run fails in its first line, before any clone.
    names = [f"test-grid-{uuid.uuid4().hex[:8]}+{i}" for i in range(2)]
    lines = "".join(f"{name} learn seed={i} \n" for i, name in enumerate(names))
    try:
        result = subprocess.run([str(ROOT / "scripts" / "grid-run"), "short"], input=lines, text=True,
                                capture_output=True, env={**os.environ, "JOBS": "1"}, timeout=60)
        assert result.returncode == 0, result.stderr
        for name in names:
            assert f"grid-run: {name} FAILED (exit 2" in result.stdout
            assert f"run name '{name}' must be letters" in (ROOT / "runs" / f"{name}.log").read_text()
    finally:
        for name in names:
            (ROOT / "runs" / f"{name}.log").unlink(missing_ok=True)


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", *args], check=True,
                          capture_output=True, text=True).stdout.strip()


def test_clone_run_keeps_a_grid_at_its_pinned_commit(tmp_path):
    """Regression: the grid's commit lived in runs/paper.rev, which a new machine's checkout does not have, so a
    grid continued there pinned a new commit; and a finished run of another commit counted as this grid's."""
    repo = tmp_path / "repo"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(repo)], check=True)
    shutil.copytree(ROOT / "scripts", repo / "scripts", dirs_exist_ok=True)  # the scripts under test, as edited
    _git(repo, "commit", "-q", "--allow-empty", "-m", "old")
    old = _git(repo, "rev-parse", "HEAD")
    _git(repo, "commit", "-q", "--allow-empty", "-m", "pinned")
    pinned = _git(repo, "rev-parse", "HEAD")
    (repo / "results" / "paper-budget").mkdir(parents=True, exist_ok=True)
    (repo / "results" / "paper-budget" / "grid-revision").write_text(pinned + "\n")
    finished = repo / "results" / "paper-budget" / "runs" / "dq-x"
    (finished / "metrics").mkdir(parents=True)
    (finished / "metrics" / "eval.json").write_text("{}")

    def clone_run():
        return subprocess.run([str(repo / "scripts" / "clone-run"), "paper", "dq-x", "seed=1"], capture_output=True,
                              text=True, timeout=60, env={k: v for k, v in os.environ.items() if k != "CLONE_REV"})

    (finished / "git-revision").write_text(pinned + "\n")
    result = clone_run()
    assert result.returncode == 0 and "clone-run dq-x: already finished" in result.stdout, result.stderr
    # A finished run of another commit is run again at the pinned one (here it stops at the missing scene).
    (finished / "git-revision").write_text(old + "\n")
    result = clone_run()
    assert f"came from commit {old[:10]}, not {pinned[:10]}: running it at {pinned[:10]}" in result.stdout
    assert result.returncode == 1 and "data/scene/robot.urdf not found" in result.stderr
    # A clone left at another commit (an earlier grid's unfinished run) is named, never reused nor deleted.
    for need in ("data/scene/robot.urdf", "data/ycb/objects.json", "dvc.lock"):
        (repo / need).parent.mkdir(parents=True, exist_ok=True)
        (repo / need).touch()
    subprocess.run(["git", "clone", "-q", str(repo), str(repo / "runs" / "dq-x")], check=True)
    _git(repo / "runs" / "dq-x", "checkout", "-q", "--detach", old)
    result = clone_run()
    assert result.returncode == 2 and result.stderr.strip().splitlines() == [
        f"error: runs/dq-x is a clone of commit {old[:10]}, not {pinned[:10]}: delete it (rm -rf runs/dq-x) to start "
        f"the run at {pinned[:10]}, or set CLONE_REV={old} to continue it there"]


def test_paper_grid_refuses_a_bad_form_or_precision_before_it_pins_or_starts_anything():
    pin = ROOT / "results" / "paper-budget" / "grid-revision"
    pinned_before = pin.read_text() if pin.exists() else None
    for env, message in (({"FORMS": "eq9 lern"}, "error: FORMS holds 'lern': use eq9, learn or both ('eq9 learn')"),
                         ({"PRECISION": "auto"}, "error: PRECISION='auto': use bf16 or fp32")):
        result = subprocess.run([str(ROOT / "scripts" / "paper-grid")], capture_output=True, text=True, timeout=60,
                                env={**os.environ, **env})
        assert result.returncode == 2 and result.stderr.strip() == message and not result.stdout
    # bf16, the pinned grid's precision or a grid of its own, is refused where the machine has no native bf16,
    # naming what to do instead.
    precision_pin = ROOT / "results" / "paper-budget" / "grid-precision"
    pinned_precision = precision_pin.read_text().strip() if precision_pin.exists() else "fp32"
    if not bf16_supported("cpu"):
        result = subprocess.run([str(ROOT / "scripts" / "paper-grid")], capture_output=True, text=True, timeout=60,
                                env={**os.environ, "PRECISION": "bf16"})
        assert result.returncode == 2 and not result.stdout
        expected = ("the grid's precision is bf16 (results/paper-budget/grid-precision): continue it on a machine "
                    "with native bf16, or run an fp32 grid of its own with PRECISION=fp32"
                    if pinned_precision == "bf16" else "leave PRECISION unset (the grid's fp32)")
        assert result.stderr.strip().endswith(f"for scripts/paper-grid: {expected}")
    assert (pin.read_text() if pin.exists() else None) == pinned_before


def test_scripts_name_the_fix_where_python_cannot_import_dqpipe(tmp_path):
    """Regression: scripts/grid-status run outside the project's environment printed Python's ModuleNotFoundError
    (`Error while finding module specification for 'dqpipe.progress'`), which does not say what to do."""
    python = tmp_path / "python"   # the base interpreter, without this environment's packages
    python.symlink_to(sys._base_executable)
    if subprocess.run([str(python), "-c", "import dqpipe"], capture_output=True).returncode == 0:
        pytest.skip("the base interpreter imports dqpipe itself")
    env = {**os.environ, "PATH": f"{tmp_path}:/usr/bin:/bin"}
    env.pop("VIRTUAL_ENV", None)
    for script in ("grid-status", "paper-grid", "paper-table"):
        result = subprocess.run([str(ROOT / "scripts" / script)], capture_output=True, text=True, env=env,
                                timeout=60)
        assert result.returncode == 2 and not result.stdout, script
        assert result.stderr.splitlines() == [
            f"error: {python} cannot import dqpipe: activate the environment you installed it in (README: Install)"]


def test_clone_run_continues_only_the_carried_state_of_a_run(tmp_path):
    """scripts/clone-run with a carried run (results/paper-budget/unfinished/NAME.*, python -m dqpipe.carry): a
    clone of another state is refused and kept; a new clone whose archive fails its check is removed again, so
    the next try is a new clone too."""
    repo = tmp_path / "repo"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(repo)], check=True)
    shutil.copytree(ROOT / "scripts", repo / "scripts", dirs_exist_ok=True)  # the scripts under test, as edited
    pinned = _git(repo, "rev-parse", "HEAD")
    (repo / "results" / "paper-budget").mkdir(parents=True, exist_ok=True)
    (repo / "results" / "paper-budget" / "grid-revision").write_text(pinned + "\n")
    for need in ("data/scene/robot.urdf", "data/ycb/objects.json", "dvc.lock", "data/robotiq/x", "data/ycb/raw/x",
                 "data/ycb/objects/x"):
        (repo / need).parent.mkdir(parents=True, exist_ok=True)
        (repo / need).touch()
    carry = repo / "results" / "paper-budget" / "unfinished"
    carry.mkdir()
    (carry / "dq-x.json").write_text(json.dumps({"sha256": "0" * 64, "commit": pinned, "stage": "pretrain",
                                                 "state": "dq-x: stopped, pretrain step 800/43500, checkpoint at 800",
                                                 "packed_at": "2026-12-18T22:16:01+00:00"}))
    (carry / "dq-x.tar.xz").write_bytes(b"not the archive the manifest names")

    def clone_run():
        return subprocess.run([str(repo / "scripts" / "clone-run"), "paper", "dq-x", "seed=1"], capture_output=True,
                              text=True, timeout=120, env={k: v for k, v in os.environ.items() if k != "CLONE_REV"})

    result = clone_run()
    last = result.stderr.strip().splitlines()[-1]
    assert result.returncode == 2 and last.startswith("error: ") and last.endswith(
        "results/paper-budget/unfinished/dq-x.tar.xz does not match its manifest's sha256 (a partial copy?): "
        "check it out again")
    assert not (repo / "runs" / "dq-x").exists()
    subprocess.run(["git", "clone", "-q", str(repo), str(repo / "runs" / "dq-x")], check=True)
    _git(repo / "runs" / "dq-x", "checkout", "-q", "--detach", pinned)
    result = clone_run()
    assert result.returncode == 2 and "are two states of one run: delete runs/dq-x" in result.stderr
    assert (repo / "runs" / "dq-x" / ".git").exists()


def test_a_clone_refused_for_a_bad_override_is_not_taken_for_a_made_one_next_time(tmp_path):
    """Regression: ``clone-run`` cloned, then applied the profiles and KEY=VALUEs; a bad value (``seed=one``) was
    refused, but the clone stayed, so the corrected command skipped the profile step and ran the full budget with
    the cloned params.yaml's seed."""
    repo = tmp_path / "repo"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(repo)], check=True)
    shutil.copytree(ROOT / "scripts", repo / "scripts", dirs_exist_ok=True)  # the scripts under test, as edited
    for need in ("data/scene/robot.urdf", "data/ycb/objects.json", "dvc.lock", "data/robotiq/x", "data/ycb/raw/x",
                 "data/ycb/objects/x"):
        (repo / need).parent.mkdir(parents=True, exist_ok=True)
        (repo / need).touch()
    env = {k: v for k, v in os.environ.items() if k != "CLONE_REV"}
    result = subprocess.run([str(repo / "scripts" / "clone-run"), "short", "dq-x", "learn", "seed=one"],
                            capture_output=True, text=True, timeout=120, env=env)
    assert result.returncode == 2 and "seed must be an integer" in result.stderr
    assert not (repo / "runs" / "dq-x").exists() and not (repo / "runs" / "dq-x.partial").exists()


@pytest.mark.parametrize("where", [".", "results"])
def test_exp_export_writes_an_experiment_as_a_run_folder_from_any_folder_of_the_checkout(tmp_path, where):
    """An experiment's commit (as `dvc exp pull` brings it: a ref under refs/exps/) becomes OUT/NAME with its
    metrics/, params.yaml, baseline revision and origin. Regression: from a subfolder, git archive took its paths
    from there ("pathspec 'metrics' did not match") and left OUT/NAME.partial behind."""
    repo = tmp_path / "repo"
    shutil.copytree(ROOT / "scripts", repo / "scripts")
    (repo / "results").mkdir()

    def git(*args):
        return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=repo, check=True,
                              capture_output=True, text=True).stdout.strip()

    git("init", "-q")
    (repo / "params.yaml").write_text("seed: 1\n")
    git("add", "-A")
    git("commit", "-qm", "baseline")
    baseline = git("rev-parse", "HEAD")
    (repo / "metrics").mkdir()
    (repo / "metrics" / "eval.json").write_text('{"episodes": 50}\n')
    git("add", "-A")
    git("commit", "-qm", "the experiment")
    git("update-ref", "refs/exps/ab/cdef0123/dq-x", "HEAD")
    git("reset", "-q", "--hard", baseline)
    result = subprocess.run([str(repo / "scripts" / "exp-export"), "out", "dq-x"], cwd=repo / where,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    run = repo / where / "out" / "dq-x"
    assert (run / "metrics" / "eval.json").read_text() == '{"episodes": 50}\n'
    assert (run / "params.yaml").read_text() == "seed: 1\n"
    assert (run / "git-revision").read_text().strip() == baseline
    assert not list((repo / where / "out").glob("*.partial"))


def test_grid_stop_also_stops_the_stage_a_run_starts_after_its_signal(tmp_path):
    """A stage that ends its last steps after the SIGTERM exits 0, and its ``dvc repro`` starts the next stage.
    Regression: grid-stop signalled only the stages it found at first, said every stage had stopped, and the next
    stage ran to its end (the carry that followed refused the run as running)."""
    import time

    repo = tmp_path / "repo"
    shutil.copytree(ROOT / "scripts", repo / "scripts")
    clone = repo / "runs" / "dq-x"
    (clone / "stages").mkdir(parents=True)
    (clone / "stages" / "pretrain.py").write_text(  # finishes its last steps whatever the signal
        "import signal, time\nsignal.signal(signal.SIGTERM, lambda *a: None)\nopen('started', 'w').close()\n"
        "time.sleep(2)\n")
    (clone / "stages" / "finetune.py").write_text(
        "import signal, sys, time\nsignal.signal(signal.SIGTERM, lambda *a: sys.exit(3))\ntime.sleep(60)\n"
        "open('finetune-finished', 'w').close()\n")
    (clone / "fake").mkdir()
    (clone / "fake" / "dvc").write_text(  # as `dvc repro` runs the stages: the next one when one exits 0
        "import subprocess, sys\n"
        "for stage in ('pretrain', 'finetune'):\n"
        "    code = subprocess.call([sys.executable, f'stages/{stage}.py'])\n"
        "    open(f'{stage}-exit', 'w').write(str(code))\n"
        "    if code:\n        sys.exit(code)\n")
    driver = subprocess.Popen([sys.executable, "fake/dvc", "repro"], cwd=clone)
    try:
        deadline = time.monotonic() + 30
        while not (clone / "started").exists():
            assert time.monotonic() < deadline
            time.sleep(0.1)
        stop = subprocess.run([str(repo / "scripts" / "grid-stop")], capture_output=True, text=True, timeout=120)
        assert stop.returncode == 0 and "every stage stopped with its checkpoint" in stop.stdout, stop.stdout + stop.stderr
        assert driver.poll() is not None  # nothing of the run is left
        assert (clone / "pretrain-exit").read_text() == "0" and (clone / "finetune-exit").read_text() == "3"
        assert not (clone / "finetune-finished").exists()
    finally:
        driver.kill()


def test_grid_stop_stops_only_the_stages_of_its_own_checkout(tmp_path):
    """Regression: ``scripts/grid-stop`` sent SIGTERM to every ``python stages/...`` on the machine (a test's
    pipeline, another checkout's grid), not only to the stages of its checkout's runs/ clones."""
    import time

    repo = tmp_path / "repo"
    shutil.copytree(ROOT / "scripts", repo / "scripts")
    stage = ("import signal, sys, time\n"
             "signal.signal(signal.SIGTERM, lambda *a: sys.exit(3))\n"
             "open('started', 'w').close()\n"
             "time.sleep(120)\n")
    processes = {}
    for where in (repo / "runs" / "dq-x", tmp_path / "elsewhere"):
        (where / "stages").mkdir(parents=True)
        (where / "stages" / "evaluate.py").write_text(stage)
        processes[where.name] = subprocess.Popen([sys.executable, "stages/evaluate.py"], cwd=where)
    try:
        deadline = time.monotonic() + 30
        while not all((p / "started").exists() for p in (repo / "runs" / "dq-x", tmp_path / "elsewhere")):
            assert time.monotonic() < deadline
            time.sleep(0.1)
        stop = subprocess.Popen([str(repo / "scripts" / "grid-stop")], stdout=subprocess.PIPE, text=True)
        assert processes["dq-x"].wait(timeout=30) == 3  # ours: stopped (and reaped here, as dvc would)
        out, _ = stop.communicate(timeout=60)
        assert stop.returncode == 0 and "every stage stopped with its checkpoint" in out
        assert processes["elsewhere"].poll() is None, out  # not ours: left running
        assert str(tmp_path / "elsewhere") not in out
    finally:
        for process in processes.values():
            process.kill()


@pytest.mark.parametrize("script", ["paper-grid", "short-ablation", "grid-run"])
def test_a_grid_script_given_an_argument_it_does_not_take_prints_its_usage_and_starts_nothing(tmp_path, script):
    """Regression: ``scripts/short-ablation --help`` (settings come through the environment) started the whole
    ablation grid; ``grid-run --help`` read its list from stdin and wrote runs/.log."""
    repo = tmp_path / "repo"
    shutil.copytree(ROOT / "scripts", repo / "scripts")
    result = subprocess.run([str(repo / "scripts" / script), "--help"], capture_output=True, text=True, timeout=30,
                            stdin=subprocess.DEVNULL, cwd=repo)
    assert result.returncode == 2 and result.stderr.startswith("usage: ") and result.stderr.count("\n") == 1
    assert not (repo / "runs").exists()
