"""python -m dqpipe.progress: a grid's runs read from their clones' files (TensorBoard logs, checkpoints)."""

import json
import shutil
from pathlib import Path

import pytest
from torch.utils.tensorboard import SummaryWriter

from dqpipe.progress import main, pace, run_progress

ROOT = Path(__file__).resolve().parents[1]
COMMIT = "376c14727c08c12d494691f7597b5f9cba1acba6"


def make_clone(runs: Path, name: str, events: list[tuple[float, int]], checkpoint_step: int | None) -> Path:
    """A run clone as scripts/clone-run leaves it mid-pretraining: detached HEAD, params.yaml, the stage's work
    folder with SB3's TensorBoard log (scalars at (wall time, step)) and the last checkpoint's state.json."""
    clone = runs / name
    (clone / ".git").mkdir(parents=True)
    (clone / ".git" / "HEAD").write_text(COMMIT + "\n")
    shutil.copy(ROOT / "params.yaml", clone / "params.yaml")
    run = clone / "models" / ".pretrain.work" / "0123abcd" / "run"
    writer = SummaryWriter(str(run / "tb" / "pretrain_1"))
    for wall_time, step in events:
        writer.add_scalar("rollout/ep_rew_mean", -1.0, step, walltime=wall_time)
    writer.close()
    if checkpoint_step is not None:
        (run / "checkpoint").mkdir()
        (run / "checkpoint" / "state.json").write_text(json.dumps({"steps": checkpoint_step}))
    return clone


def test_pace_is_over_the_last_window_of_the_log():
    events = [(0.0, 0), (100.0, 2800), (200.0, 5000), (800.0, 6800), (1400.0, 8600)]
    assert pace(events, window_s=600) == (3.0, 6800)  # the warm-up's fast steps are outside the window
    assert pace(events, window_s=10) == (3.0, 6800)  # a window shorter than the log's spacing: the last two events
    assert pace(events[:1], window_s=600) is None
    # SB3 logs several scalars per logged step, microseconds apart: one logged step is no pace (a resumed
    # session's first log read as "0.0 steps/s in the warm-up"), and the scalars of a step are one point.
    one_log = [(1000.0, 1280), (1000.0001, 1280), (1000.0002, 1280)]
    assert pace(one_log, window_s=600) is None
    assert pace([(0.0, 0), (0.0001, 0), *[(t + 100.0, 300) for t, _ in one_log]], window_s=600) == (
        pytest.approx(300 / 1100.0), 0)


def test_progress_reports_step_checkpoint_pace_and_eta_of_each_run(tmp_path, capsys):
    runs, results = tmp_path / "runs", tmp_path / "results"
    trained = make_clone(runs, "dq-eq9-s1", [(0.0, 0), (200.0, 5000), (800.0, 6800), (1400.0, 8600)], 5000)
    warm = make_clone(runs, "euler-eq9-s1", [(0.0, 0), (100.0, 2000), (200.0, 4000)], None)
    running = {trained.resolve(), warm.resolve()}
    # 43 500 - 8 600 steps left at 3 steps/s: 194 min.
    assert run_progress(trained, results, 600, running).line() == (
        "dq-eq9-s1: running, pretrain step 8600/43500, checkpoint at 5000, 3.0 steps/s, ETA 194 min")
    assert run_progress(warm, results, 600, running).line() == (
        "euler-eq9-s1: running, pretrain step 4000/43500, checkpoint at none yet, "
        "20.0 steps/s in the warm-up, without updates: no ETA yet")
    # A window that ends past the warm-up (5 000 steps) still holds some of it: it said "in the warm-up".
    partly = make_clone(runs, "dq-learn-s1", [(0.0, 3000), (100.0, 5000), (200.0, 7000)], 5000)
    assert run_progress(partly, results, 600, {partly.resolve()}).line() == (
        "dq-learn-s1: running, pretrain step 7000/43500, checkpoint at 5000, "
        "20.0 steps/s, the first 2000 in the warm-up without updates: no ETA yet")
    shutil.rmtree(partly)
    assert run_progress(trained, results, 600, set()).line() == (
        "dq-eq9-s1: stopped, pretrain step 8600/43500, checkpoint at 5000")
    # Stopped with a checkpoint saved after the last log: it said "step 25920/43500, checkpoint at 26040".
    ahead = make_clone(runs, "dq-eq9-s2", [(0.0, 0), (100.0, 25920)], 26040)
    assert run_progress(ahead, results, 600, set()).line() == (
        "dq-eq9-s2: stopped, pretrain step 26040/43500, checkpoint at 26040")
    shutil.rmtree(ahead)
    # A stage setting up (no TensorBoard log, no checkpoint yet) was "step None/43500".
    starting = make_clone(runs, "dq-learn-s1", [], None)
    assert run_progress(starting, results, 600, {starting.resolve()}).line() == (
        "dq-learn-s1: running, pretrain starting: no step logged yet")
    shutil.rmtree(starting)
    # Finished: its results folder holds the clone's commit; a finished run of another commit is not this one.
    (results / "dq-eq9-s1" / "metrics").mkdir(parents=True)
    (results / "dq-eq9-s1" / "metrics" / "eval.json").write_text("{}")
    (results / "dq-eq9-s1" / "git-revision").write_text("d6dd101583" + "0" * 30 + "\n")
    assert run_progress(trained, results, 600, set()).state == "stopped"
    (results / "dq-eq9-s1" / "git-revision").write_text(COMMIT + "\n")
    assert run_progress(trained, results, 600, set()).line() == "dq-eq9-s1: finished"
    assert main(["--runs-dir", str(runs), "--results-dir", str(results)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == ["dq-eq9-s1: finished", "euler-eq9-s1: stopped, pretrain step 4000/43500, checkpoint at none yet"]


def test_progress_between_and_after_the_training_stages_names_the_last_finished_stage(tmp_path):
    # Once a training stage is done, DVC has moved its work folder away: the run was reported "not started"
    # while it evaluated, and between pre-training and fine-tuning.
    runs, results = tmp_path / "runs", tmp_path / "results"
    clone = make_clone(runs, "dq-eq9-s1", [(0.0, 0), (200.0, 5000)], 5000)
    shutil.rmtree(clone / "models" / ".pretrain.work")
    (clone / "metrics" / "pretrain").mkdir(parents=True)
    (clone / "metrics" / "pretrain" / "summary.json").write_text("{}")
    assert run_progress(clone, results, 600, set()).line() == "dq-eq9-s1: stopped, pretrain done"
    assert run_progress(clone, results, 600, {clone.resolve()}).line() == "dq-eq9-s1: running, pretrain done"
    (clone / "metrics" / "finetune").mkdir()
    (clone / "metrics" / "finetune" / "summary.json").write_text("{}")
    assert run_progress(clone, results, 600, {clone.resolve()}).line() == (
        "dq-eq9-s1: running, finetune done, evaluating")


def test_progress_without_runs_says_how_to_start_them(tmp_path, capsys):
    assert main(["--runs-dir", str(tmp_path / "runs")]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: no run clones in {tmp_path / 'runs'}/: start a grid (scripts/paper-grid) or pass --runs-dir")
