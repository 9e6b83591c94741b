"""Reading metrics files of real runs. A missing file is an AssetError that names the stage which writes it."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import yaml

from dqpipe.compute_record import merge
from dqpipe.config import yaml_line
from dqpipe.errors import AssetError

TRAINING_STAGES = ("pretrain", "finetune")
POLICY_LABELS = {
    "agent": "agent",
    "shuffled_images": "agent, shuffled images",
    "do_nothing": "do nothing",
    "blind": "blind (one fixed pose)",
    "oracle": "oracle",
}
"""The policies an evaluation section holds, in the order the reports show them."""
FIXED_POLICIES = ("do_nothing", "blind", "oracle")
"""The policies of :data:`POLICY_LABELS` that do not learn: every run evaluates the same policy on the same episodes."""


def reported_error_metrics(summaries: Iterable[Mapping]) -> tuple[tuple[str, str], ...]:
    """(key, label) of the errors a table shows for ``summaries`` (reach sections, or table rows keyed by
    metric): :data:`ERROR_METRICS`, then each of :data:`OPTIONAL_ERROR_METRICS` that every one of them holds, so
    that a figure is never a mean over some of the runs only."""
    summaries = list(summaries)
    return ERROR_METRICS + tuple(m for m in OPTIONAL_ERROR_METRICS if summaries and all(m[0] in s for s in summaries))


def policy_sections(section: Mapping | None) -> dict[str, Mapping]:
    """The agent's, the baselines' and the camera check's summaries of one eval.json section, by policy."""
    if not section:
        return {}
    found = {"agent": section, "oracle": section.get("oracle"),
             **(section.get("baselines") or {}), **(section.get("ablation") or {})}
    return {name: found[name] for name in POLICY_LABELS if found.get(name)}


def episode_count(part: Mapping) -> int:
    """The episodes a summary of ``eval.json`` stands on: its ``episodes`` (the top level, each object), else its
    reach error's ``n`` (the held-out and oracle sections, which hold no count of their own); 0 if neither.
    Regression: those sections' Wilson intervals were taken over 0 episodes, so their bars had no error bar."""
    if "episodes" in part:
        return int(part["episodes"])
    return int(part.get("reach", {}).get("linear_error_m", {}).get("n", 0))


ERROR_METRICS = (("linear_error_m", "linear error (m)"), ("angle_error_rad", "angle error (rad)"))
OPTIONAL_ERROR_METRICS = (("angle_error_equivalent_rad", "angle error, nearest equivalent grasp (rad)"),)
"""Not the paper's: the angle to the nearest grasp the object's symmetry makes equivalent (dqpipe.evaluate),
which evaluations before 2026-12-18 did not measure."""
METRIC_RANGES = {"linear_error_m": (0.0, math.inf), "angle_error_rad": (0.0, math.pi),
                 "angle_error_equivalent_rad": (0.0, math.pi), "success_rate": (0.0, 1.0)}
"""The values each metric can take (a rotation angle is at most π): what an interval is clipped to when drawn."""


# ---------------------------------------------------------------------------------------------------------------
# Reading metrics files. A missing file is an AssetError that names the stage which writes it.

def missing_file(path: Path, stage: str) -> AssetError:
    return AssetError(f"{path} not found: run `dvc repro {stage}` first (the report reads metrics files only)")


def read_evaluation(metrics_dir: Path) -> dict:
    """``eval.json`` with ``eval_per_object.json``'s per-object figures merged in as ``per_object``
    (under the agent, ``oracle``, ``held_out`` and ``held_out.oracle`` sections)."""
    metrics = read_json(Path(metrics_dir) / "eval.json", "evaluate")
    for key, value in metrics.pop("run", {}).items():  # the evaluate stage keeps reward, seed, model under "run"
        metrics.setdefault(key, value)
    per_object_path = Path(metrics_dir) / "eval_per_object.json"
    if per_object_path.exists():
        per_object = read_json(per_object_path, "evaluate")
        sections = {"train": metrics, "held_out": metrics.get("held_out")}
        for split, section in sections.items():
            if section is None or split not in per_object:
                continue
            section["per_object"] = per_object[split].get("agent", {})
            if "oracle" in section:
                section["oracle"]["per_object"] = per_object[split].get("oracle", {})
    return metrics


def read_json(path: Path, stage: str) -> dict:
    """A metrics JSON file; AssetError naming ``stage`` when it is missing or unreadable."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise missing_file(path, stage) from None
    except json.JSONDecodeError:
        raise AssetError(f"{path} is not valid JSON: re-run `dvc repro {stage}`") from None


def read_csv_columns(path: Path, stage: str, numeric: Sequence[str],
                     where: Mapping[str, str] | None = None) -> dict[str, np.ndarray]:
    """The ``numeric`` columns of a metrics CSV as float arrays (empty arrays for a header-only file), of the rows
    whose ``where`` columns hold the given text (every row without ``where``)."""
    path = Path(path)
    try:
        with path.open(newline="") as handle:
            reader = csv.DictReader(handle)
            rows = list(reader)
            header = reader.fieldnames or []
    except FileNotFoundError:
        raise missing_file(path, stage) from None
    except (UnicodeDecodeError, csv.Error):
        raise AssetError(f"{path} is not a readable CSV: re-run `dvc repro {stage}` (or restore the file)") from None
    absent = [c for c in (*numeric, *(where or {})) if c not in header]
    if absent:
        raise AssetError(f"{path} has no column {absent[0]!r}: re-run `dvc repro {stage}`")
    # Line numbers stay the file's: line i + 2 (the header is line 1; the stages write no multi-line cells).
    for i, row in enumerate(rows):
        if None in row or None in row.values():  # cells past the header's (rows run together), or a row cut short
            raise AssetError(f"{path} line {i + 2} has {'more' if None in row else 'fewer'} cells than its header: "
                             f"re-run `dvc repro {stage}` (or restore the file)")
    rows = [(i, row) for i, row in enumerate(rows) if all(row[c] == v for c, v in (where or {}).items())]
    columns = {c: np.empty(len(rows), dtype=np.float64) for c in numeric}
    for j, (i, row) in enumerate(rows):
        for c in numeric:
            try:
                columns[c][j] = float(row[c])
            except (TypeError, ValueError):  # TypeError: a row cut short (the cell is None)
                raise AssetError(f"{path} line {i + 2}, column {c!r}: {row[c]!r} is not a number: re-run "
                                 f"`dvc repro {stage}` (or restore the file)") from None
    return columns


@dataclasses.dataclass(frozen=True)
class TrainingCurve:
    """Episode returns against env steps, pre-training then fine-tuning on one step axis.

    ``finetune_start_step`` is where fine-tuning begins on that axis (its own steps are offset by it).
    """

    steps: np.ndarray
    returns: np.ndarray
    stage: np.ndarray  # "pretrain" | "finetune" per episode
    finetune_start_step: float


def read_training_curve(metrics_dir: Path) -> TrainingCurve:
    """Pre-training and fine-tuning episodes of one run, fine-tuning steps offset after pre-training's."""
    metrics_dir = Path(metrics_dir)
    pre = read_csv_columns(metrics_dir / "pretrain" / "episodes.csv", "pretrain", ("step", "return"))
    fine = read_csv_columns(metrics_dir / "finetune" / "episodes.csv", "finetune", ("step", "return"))
    summary_path = metrics_dir / "pretrain" / "summary.json"
    pretrain_steps = read_json(summary_path, "pretrain").get("steps") if summary_path.exists() else None
    last_pre = float(pre["step"].max()) if len(pre["step"]) else 0.0
    offset = float(pretrain_steps) if pretrain_steps is not None else last_pre
    # Fine-tuning counts its own steps from 0; if a learner ever continues the counter, don't offset twice.
    if len(fine["step"]) and fine["step"].min() > last_pre:
        offset = 0.0
    return TrainingCurve(
        steps=np.concatenate([pre["step"], fine["step"] + offset]),
        returns=np.concatenate([pre["return"], fine["return"]]),
        stage=np.array(["pretrain"] * len(pre["step"]) + ["finetune"] * len(fine["step"])),
        finetune_start_step=offset if offset else last_pre,
    )


def read_validation(metrics_dir: Path, stage: str) -> dict[str, np.ndarray]:
    return read_csv_columns(Path(metrics_dir) / stage / "validation.csv", stage,
                            ("step", "mean_return", "linear_error_m", "angle_error_rad"))


# ---------------------------------------------------------------------------------------------------------------
# Runs and experiments for the aggregate report.

@dataclasses.dataclass(frozen=True)
class RunMetrics:
    """One training run's evaluation (eval.json) and, where its folder was given, its training curve."""

    name: str
    reward: str
    seed: int | None
    eval: dict
    curve: TrainingCurve | None = None
    reward_form: str = "eq9"
    """eq9 where the run predates the param (it was the only form)."""
    params: Mapping = dataclasses.field(default_factory=dict)
    """The run's params.yaml (empty where it was not given): what the aggregate report groups runs by."""
    revision: str | None = None
    """The git commit the run's code came from, where known (``git-revision`` beside ``metrics/``, or an
    experiment's baseline commit)."""
    compute: Mapping | None = None
    """What computed the run (:mod:`dqpipe.learn.compute`: device, precision, processor, ...), its training stages'
    ``summary.json`` records merged; None where the code predates the record."""
    wall_time_s: float | None = None
    """:func:`run_wall_time_s` (seconds; None where a training stage's or the evaluation's time is not recorded)."""
    metrics_dir: Path | None = None
    """The run's ``metrics/`` folder where it was read from one (its ``eval_episodes.csv``: every episode's row)."""


TRAINING_SUMMARIES = tuple(f"metrics/{stage}/summary.json" for stage in TRAINING_STAGES)


def run_compute(summaries: Sequence[Mapping | None]) -> dict | None:
    """The ``compute`` records of a run's training summaries merged into one (None where none has one)."""
    records = [s["compute"] for s in summaries if s and isinstance(s.get("compute"), Mapping)]
    return merge(records) if records else None


def run_wall_time_s(summaries: Sequence[Mapping | None], metrics: Mapping, *, partial: bool = False) -> float | None:
    """A run's wall time in seconds: its training stages' (every session's) plus its evaluation's; None where one of
    them is not recorded (code before a357cde: no ``wall_seconds``), so that a missing time never counts as 0 s.
    ``partial``: the sum of what is recorded instead (a stage's last session where only that is), as ``table.csv``
    documents it."""
    if partial:
        training = sum(float(s.get("wall_seconds", s.get("wall_seconds_this_session", 0.0))) for s in summaries if s)
        return training + float(metrics.get("wall_seconds", 0.0))
    if any(not s or "wall_seconds" not in s for s in summaries) or "wall_seconds" not in metrics:
        return None
    return sum(float(s["wall_seconds"]) for s in summaries) + float(metrics["wall_seconds"])


@dataclasses.dataclass(frozen=True)
class RunFiles:
    """What a run folder holds, read once: ``metrics/eval.json``, ``params.yaml`` ({} where absent) and the
    training stages' ``summary.json`` (None where absent), in :data:`TRAINING_STAGES` order."""

    eval: dict
    params: dict
    summaries: tuple[dict | None, ...]


def read_run_params(path: Path) -> dict:
    """A run folder's ``params.yaml`` as a mapping ({} where absent); AssetError where it is not one."""
    path = Path(path)
    if not path.exists():
        return {}
    fix = f"restore it from git, or copy it from the run's clone (runs/{path.parent.name}/params.yaml)"
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise AssetError(f"{path} is not valid YAML{yaml_line(exc)}: {fix}") from None
    if not isinstance(raw, Mapping):
        raise AssetError(f"{path} holds a {type(raw).__name__}, not the params mapping: {fix}")
    return raw


def read_run_files(run_dir: Path) -> RunFiles:
    run_dir = Path(run_dir)
    raw = read_run_params(run_dir / "params.yaml")
    summaries = tuple(read_json(run_dir / p, p) if (run_dir / p).exists() else None for p in TRAINING_SUMMARIES)
    return RunFiles(eval=read_evaluation(run_dir / "metrics"), params=raw, summaries=summaries)


def load_run(run_dir: Path) -> RunMetrics:
    """A run folder holding ``metrics/`` (and ``params.yaml``), e.g. from ``dvc exp apply`` + copy."""
    run_dir = Path(run_dir)
    files = read_run_files(run_dir)
    metrics, raw = files.eval, files.params
    reward = metrics.get("reward", raw.get("reward"))
    if reward is None:
        raise AssetError(f"{run_dir}: neither metrics/eval.json nor params.yaml names the reward: re-run `dvc repro evaluate`")
    revision_file = run_dir / "git-revision"
    revision = revision_file.read_text().strip() or None if revision_file.exists() else None
    return RunMetrics(name=run_dir.name, reward=reward, seed=metrics.get("seed", raw.get("seed")), eval=metrics,
                      curve=read_training_curve(run_dir / "metrics"),
                      reward_form=metrics.get("reward_form", raw.get("reward_form", "eq9")), params=raw, revision=revision,
                      compute=run_compute(files.summaries), wall_time_s=run_wall_time_s(files.summaries, metrics),
                      metrics_dir=run_dir / "metrics")


def _file_data(files: Mapping | None, path: str) -> dict | None:
    entry = (files or {}).get(path) or {}
    return entry.get("data") if isinstance(entry, Mapping) else None


def _is_exp_show(exp_show) -> bool:
    """Whether parsed JSON has the shape :func:`runs_from_exp_show` reads: a list of revision mappings (each
    ``data`` null or a mapping), each ``experiments`` null or a list of range mappings whose ``revs`` are null or
    a list of revision mappings."""
    def mappings(items) -> bool:
        return items is None or isinstance(items, list) and all(isinstance(i, Mapping) for i in items)

    def revisions(items) -> bool:
        return mappings(items) and all(r.get("data") is None or isinstance(r["data"], Mapping) for r in items or ())

    if not isinstance(exp_show, list) or not revisions(exp_show):
        return False
    ranges = [top.get("experiments") for top in exp_show]
    return all(mappings(r) for r in ranges) and all(revisions(e.get("revs")) for r in ranges for e in r or ())


def read_exp_show(path: Path) -> list[Mapping]:
    """The revisions in a ``dvc exp show --json`` file (for :func:`runs_from_exp_show`); AssetError, naming the
    command that writes it, where the file is missing, not JSON or not that command's output."""
    path = Path(path)
    fix = f"write it with `dvc exp show --json > {path}`"
    try:
        exp_show = json.loads(path.read_text())
    except FileNotFoundError:
        raise AssetError(f"{path} not found: {fix}") from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise AssetError(f"{path} is not readable JSON: {fix}") from None
    if not _is_exp_show(exp_show):
        raise AssetError(f"{path} is not `dvc exp show --json` output (a list of revisions): {fix}")
    return exp_show


def runs_from_exp_show(exp_show: Sequence[Mapping], eval_path: str = "metrics/eval.json") -> list[RunMetrics]:
    """Runs from ``dvc exp show --json`` (DVC 3.x): baseline revisions and their experiments.

    The format is a list of revisions ``{rev, name, data: {params, metrics, ...}, error, experiments}``; each
    ``experiments`` is null or a list of ranges ``{name, revs: [same revision shape], executor}``. Revisions
    without ``metrics/eval.json`` (not evaluated, failed, queued) are skipped; so is the workspace when it
    only repeats a committed revision's metrics (same file content). Curves are not in that output: they stay None.
    """
    entries = []
    for top in exp_show:
        # The code an experiment ran is its baseline commit's (the experiment's own commit adds its results).
        baseline = top.get("rev") if len(str(top.get("rev", ""))) == 40 else None
        entries.append({**top, "baseline": baseline})
        for exp_range in top.get("experiments") or ():
            for rev in exp_range.get("revs") or ():
                entries.append({**rev, "name": rev.get("name") or exp_range.get("name"), "baseline": baseline})
    # A committed revision's name beats "workspace" when both report the same file.
    entries.sort(key=lambda e: e.get("rev") == "workspace")
    runs, seen = [], set()
    for entry in entries:
        data = entry.get("data") or {}
        metrics = _file_data(data.get("metrics"), eval_path)
        if entry.get("error") or not metrics:
            continue
        key = json.dumps(metrics, sort_keys=True)
        if key in seen:  # the workspace and its baseline commit often report the very same file
            continue
        seen.add(key)
        params = _file_data(data.get("params"), "params.yaml") or {}
        reward = metrics.get("reward", params.get("reward"))
        if reward is None:
            continue
        rev = str(entry.get("rev", "?"))
        name = entry.get("name") or (rev[:7] if len(rev) == 40 else rev)
        summaries = [_file_data(data.get("metrics"), p) for p in TRAINING_SUMMARIES]
        runs.append(RunMetrics(name=name, reward=reward, seed=metrics.get("seed", params.get("seed")), eval=metrics,
                               reward_form=metrics.get("reward_form", params.get("reward_form", "eq9")), params=params,
                               revision=entry.get("baseline"), compute=run_compute(summaries),
                               wall_time_s=run_wall_time_s(summaries, metrics)))
    return runs
