"""How far the runs of a grid are, read from their clones (``runs/NAME/``, made by ``scripts/clone-run``).

Per run: its state (running: ``dvc repro`` or a stage process works in the clone; finished: its results folder holds
the clone's commit's ``eval.json``; stopped: neither), the stage it is in (after the training stages, the last one
that finished: its ``metrics/<stage>/summary.json``), the env step it reached (its TensorBoard log, which
SB3 writes every few episodes), the step of its last checkpoint (what a resume continues from), its pace over the
last ``window_s`` seconds of that log, and the ETA of the stage at that pace (``dqpipe.learn.pace``: none from a window
that holds warm-up steps).

    python -m dqpipe.progress [--runs-dir runs] [--results-dir results/paper-budget/runs] [--window-s 600]

Reads files only; never touches a run.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

from dqpipe.config import load_params
from dqpipe.errors import DqpipeError
from dqpipe.learn.checkpoint import latest_checkpoint
from dqpipe.learn.pace import pace_text

STAGES = ("pretrain", "finetune")


@dataclasses.dataclass(frozen=True)
class RunProgress:
    name: str
    state: str  # running | stopped | finished | not started
    stage: str | None = None  # the training stage in progress (or the last one logged)
    step: int | None = None  # env steps of that stage, from its TensorBoard log
    total_steps: int | None = None
    checkpoint_step: int | None = None  # env steps of its last checkpoint (a resume starts there)
    steps_per_s: float | None = None  # over the last window of the log
    window_start: int | None = None  # the env step that window starts at
    learning_starts: int | None = None  # the stage's warm-up ends at this env step (dqpipe.learn.pace)
    finished_stage: str | None = None  # with no training stage in progress: the last one that finished

    def line(self) -> str:
        if self.stage is None:
            if self.finished_stage is None:
                return f"{self.name}: {self.state}"
            after = ", evaluating" if self.state == "running" and self.finished_stage == STAGES[-1] else ""
            return f"{self.name}: {self.state}, {self.finished_stage} done{after}"
        if self.step is None:  # the stage's set-up (e.g. rendering its posed scenes) comes before its first log
            return f"{self.name}: {self.state}, {self.stage} starting: no step logged yet"
        parts = [f"{self.name}: {self.state}, {self.stage} step {self.step}/{self.total_steps}",
                 f"checkpoint at {self.checkpoint_step if self.checkpoint_step is not None else 'none yet'}"]
        if self.steps_per_s is not None:
            parts.append(pace_text(self.steps_per_s, self.window_start, self.step, self.total_steps,
                                   self.learning_starts, "", "no ETA yet"))
        return ", ".join(parts)


def tensorboard_steps(event_file: Path) -> list[tuple[float, int]]:
    """(wall time s, env step) of every scalar event in a TensorBoard file, in the order written."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    return [(event.wall_time, int(event.step)) for event in EventFileLoader(str(event_file)).Load()
            if event.HasField("summary")]


def pace(events: list[tuple[float, int]], window_s: float) -> tuple[float, int] | None:
    """(env steps per second over the last ``window_s`` of ``events``, the step the window starts at), or None
    with fewer than two logged steps. SB3 writes several scalars at each logged step, microseconds apart: they
    are one point, not a pace (a resumed session's first log once read as 0.0 steps/s)."""
    if not events:
        return None
    end_time, end_step = events[-1]
    earlier = [(t, s) for t, s in events if s < end_step]
    if not earlier:
        return None
    # The window's first event, else (a window shorter than the log's spacing) the step logged before the last.
    start_time, start_step = next(((t, s) for t, s in earlier if t >= end_time - window_s), earlier[-1])
    if end_time <= start_time:
        return None
    return (end_step - start_step) / (end_time - start_time), start_step


def _stage_process_cwds() -> set[Path]:
    """The working folders of the ``dvc repro`` and stage processes running on this machine (``dvc repro`` too: it
    runs between one stage's process and the next)."""
    cwds = set()
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            if "python" in cmdline and ("stages/" in cmdline or "dvc repro" in cmdline):
                cwds.add(Path(os.readlink(f"/proc/{pid}/cwd")).resolve())
        except OSError:
            continue  # gone, or not ours to read
    return cwds


def _head(clone: Path) -> str | None:
    head = (clone / ".git" / "HEAD").read_text().strip() if (clone / ".git" / "HEAD").exists() else None
    return head if head and not head.startswith("ref:") else None  # clone-run detaches at the pinned commit


def latest_work_dir(clone: Path, stage: str) -> Path | None:
    """The newest work folder of ``stage`` in ``clone`` (``models/.<stage>.work/<fingerprint>/``), or None."""
    work = sorted((Path(clone) / "models" / f".{stage}.work").glob("*/"), key=lambda d: d.stat().st_mtime)
    return work[-1] if work else None


def run_progress(clone: Path, results_dir: Path, window_s: float = 600.0,
                 running_cwds: set[Path] | None = None) -> RunProgress:
    clone = Path(clone)
    running_cwds = _stage_process_cwds() if running_cwds is None else running_cwds
    finished = results_dir / clone.name
    if (finished / "metrics" / "eval.json").exists() and (
            (finished / "git-revision").read_text().strip() if (finished / "git-revision").exists() else None) == _head(clone):
        return RunProgress(clone.name, "finished")
    state = "running" if clone.resolve() in running_cwds else "stopped"
    params = load_params(clone / "params.yaml")
    learning_starts = {"pretrain": params.sac.learning_starts, "finetune": params.finetune.warmup_steps}
    for stage in reversed(STAGES):
        work = latest_work_dir(clone, stage)
        if work is None:
            continue
        total = getattr(params, stage).steps
        found = latest_checkpoint(work / "run" / "checkpoint")
        checkpoint = int(found[1]["steps"]) if found else None
        event_files = sorted((work / "run" / "tb").glob("*/events.out.tfevents.*"), key=lambda f: f.stat().st_mtime)
        events = tensorboard_steps(event_files[-1]) if event_files else []
        # SB3 logs every few episodes, so a checkpoint saved (e.g. at a stop) after the last log is further on.
        step = max((s for s in (events[-1][1] if events else None, checkpoint) if s is not None), default=None)
        rate = pace(events, window_s) if state == "running" else None
        if rate is None:
            return RunProgress(clone.name, state, stage, step, total, checkpoint)
        steps_per_s, window_start = rate
        return RunProgress(clone.name, state, stage, step, total, checkpoint, steps_per_s, window_start,
                           learning_starts[stage])
    finished_stages = [stage for stage in STAGES if (clone / "metrics" / stage / "summary.json").exists()]
    if finished_stages:
        return RunProgress(clone.name, state, finished_stage=finished_stages[-1])
    return RunProgress(clone.name, state if state == "running" else "not started")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dqpipe.progress", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs-dir", type=Path, default=Path("runs"))
    parser.add_argument("--results-dir", type=Path, default=Path("results/paper-budget/runs"),
                        help="where a finished run's metrics are copied (scripts/clone-run)")
    parser.add_argument("--window-s", type=float, default=600.0, help="the pace is measured over this much of the log")
    args = parser.parse_args(argv)
    clones = sorted(d for d in args.runs_dir.glob("*/") if (d / ".git").exists()) if args.runs_dir.is_dir() else []
    if not clones:
        print(f"error: no run clones in {args.runs_dir}/: start a grid (scripts/paper-grid) or pass --runs-dir",
              file=sys.stderr)
        return 2
    cwds = _stage_process_cwds()
    try:
        for clone in clones:
            print(run_progress(clone, args.results_dir, args.window_s, cwds).line())
    except DqpipeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
