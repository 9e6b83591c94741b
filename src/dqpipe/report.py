"""Figures and ``report.md`` from metrics files only: no number in the report is typed by hand.

Inputs (written by the training and evaluate stages, see ``dqpipe.learn.train`` and ``dqpipe.evaluate``):

- ``metrics/eval.json``: final reach errors (metres, radians) with 95 % t-intervals, success and grasp rates,
  overall, per object, for the oracle and for the held-out objects;
- ``metrics/{pretrain,finetune}/episodes.csv``: every training episode (env step at its end, return);
- ``metrics/{pretrain,finetune}/validation.csv`` and ``summary.json``: validations and the best checkpoint.

Two entry points:

- :func:`build_report` (the DVC ``report`` stage): one run, ``report.md`` and ``figures/*.png``;
- ``python -m dqpipe.report aggregate --runs DIR... [--experiments exp.json] --out reports/aggregate``:
  several runs (seeds) per reward, Fig. 3 with a band over seeds and Table III with t-intervals over seeds.

Figures are drawn with matplotlib's Agg renderer on ``matplotlib.figure.Figure`` objects (no pyplot
global state, no display needed).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import json
import math
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import yaml
from matplotlib.figure import Figure
from scipy import stats

from dqpipe.cli import exit_status
from dqpipe.errors import AssetError, DqpipeError
from dqpipe.stats import interval
from dqpipe.io import atomic_dir, write_json_atomic

# Source: Frau-Alfaro et al., "Robotic approach trajectory using Reinforcement Learning with Dual Quaternions",
# Table III (final error between the end effector and the object pose, mean of 50 evaluation episodes).
# Their "Linear reward agent" row is the Euler baseline.
PAPER_TABLE_III = {
    "dq": {"linear_error_m": 0.11, "angle_error_rad": 0.80},
    "euler": {"linear_error_m": 0.71, "angle_error_rad": 1.45},
}
# Source: the authors' plotting script for Fig. 4 (repository DanielFrauAlfaro/ur5-rl), as summarised in
# shared/paper/README.md: grasp success about 0.7 ± 0.2 for DQ against 0.15 ± 0.1 for Euler.
PAPER_GRASP_SUCCESS = {"dq": (0.7, 0.2), "euler": (0.15, 0.1)}
PAPER_GRASP_SOURCE = "the authors' plotting script for Fig. 4 (DanielFrauAlfaro/ur5-rl), not the paper's text"

REWARD_LABELS = {"dq": "DQ", "euler": "Euler"}
ERROR_METRICS = (("linear_error_m", "linear error (m)"), ("angle_error_rad", "angle error (rad)"))
TRAINING_STAGES = ("pretrain", "finetune")
DEFAULT_PARAMS_SECTIONS = ("seed", "reward", "objects", "env", "reward_params", "sac", "pretrain", "finetune", "evaluate")
FIGURES = {
    "training_reward": "training_reward.png",
    "table_iii": "table_iii.png",
    "grasp_success": "grasp_success.png",
    "validation": "validation.png",
}


# ---------------------------------------------------------------------------------------------------------------
# Reading metrics files. A missing file is an AssetError that names the stage which writes it.

def _missing(path: Path, stage: str) -> AssetError:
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
        raise _missing(path, stage) from None
    except json.JSONDecodeError:
        raise AssetError(f"{path} is not valid JSON: re-run `dvc repro {stage}`") from None


def read_csv_columns(path: Path, stage: str, numeric: Sequence[str]) -> dict[str, np.ndarray]:
    """The ``numeric`` columns of a metrics CSV as float arrays (empty arrays for a header-only file)."""
    path = Path(path)
    try:
        with path.open(newline="") as handle:
            reader = csv.DictReader(handle)
            rows = list(reader)
            header = reader.fieldnames or []
    except FileNotFoundError:
        raise _missing(path, stage) from None
    absent = [c for c in numeric if c not in header]
    if absent:
        raise AssetError(f"{path} has no column {absent[0]!r}: re-run `dvc repro {stage}`")
    return {c: np.array([float(r[c]) for r in rows], dtype=np.float64) for c in numeric}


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
# Statistics.

def rolling_mean(values: Sequence[float], window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` values (fewer at the start), same length as ``values``."""
    if window < 1:
        raise ValueError("window must be >= 1")
    values = np.asarray(values, dtype=np.float64)
    cumsum = np.concatenate([[0.0], np.cumsum(values)])
    idx = np.arange(1, len(values) + 1)
    start = np.maximum(idx - window, 0)
    return (cumsum[idx] - cumsum[start]) / (idx - start)


def smoothed_curve(curve: TrainingCurve, window: int) -> np.ndarray:
    """Rolling mean of the returns, restarted at fine-tuning so the two phases are not averaged together."""
    out = np.empty_like(curve.returns)
    for stage in TRAINING_STAGES:
        mask = curve.stage == stage
        out[mask] = rolling_mean(curve.returns[mask], window)
    return out


def seed_interval(values: Sequence[float], confidence: float = 0.95) -> dict:
    """:func:`dqpipe.stats.interval` over ``values``, one per seed."""
    return interval(values, confidence)


def wilson_interval(rate: float, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate measured on ``n`` episodes."""
    if n <= 0 or not math.isfinite(rate):
        return (math.nan, math.nan)
    z = float(stats.norm.ppf(0.5 + confidence / 2))
    centre = (rate + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(rate * (1 - rate) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # The interval always contains the rate; rounding would otherwise put it just outside at 0 or 1.
    return (min(rate, max(0.0, centre - half)), max(rate, min(1.0, centre + half)))


def band_over_seeds(curves: Sequence[tuple[np.ndarray, np.ndarray]], points: int = 200) -> dict[str, np.ndarray]:
    """Mean, std, min and max over several (steps, smoothed returns) curves on their common step range."""
    lo = max(float(s[0]) for s, _ in curves)
    hi = min(float(s[-1]) for s, _ in curves)
    if hi <= lo:
        raise DqpipeError("the runs' training curves share no step range: aggregate runs of the same length")
    grid = np.linspace(lo, hi, points)
    stacked = np.stack([np.interp(grid, s, r) for s, r in curves])
    return {"step": grid, "mean": stacked.mean(0), "std": stacked.std(0, ddof=1) if len(curves) > 1 else np.zeros(points),
            "min": stacked.min(0), "max": stacked.max(0), "n": np.full(points, len(curves))}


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


def load_run(run_dir: Path) -> RunMetrics:
    """A run folder holding ``metrics/`` (and ``params.yaml``), e.g. from ``dvc exp apply`` + copy."""
    run_dir = Path(run_dir)
    metrics = read_evaluation(run_dir / "metrics")
    raw = {}
    if (run_dir / "params.yaml").exists():
        raw = yaml.safe_load((run_dir / "params.yaml").read_text()) or {}
    reward = metrics.get("reward", raw.get("reward"))
    if reward is None:
        raise AssetError(f"{run_dir}: neither metrics/eval.json nor params.yaml names the reward: re-run `dvc repro evaluate`")
    return RunMetrics(name=run_dir.name, reward=reward, seed=metrics.get("seed", raw.get("seed")), eval=metrics,
                      curve=read_training_curve(run_dir / "metrics"))


def _file_data(files: Mapping | None, path: str) -> dict | None:
    entry = (files or {}).get(path) or {}
    return entry.get("data") if isinstance(entry, Mapping) else None


def runs_from_exp_show(exp_show: Sequence[Mapping], eval_path: str = "metrics/eval.json") -> list[RunMetrics]:
    """Runs from ``dvc exp show --json`` (DVC 3.x): baseline revisions and their experiments.

    The format is a list of revisions ``{rev, name, data: {params, metrics, ...}, error, experiments}``; each
    ``experiments`` is null or a list of ranges ``{name, revs: [same revision shape], executor}``. Revisions
    without ``metrics/eval.json`` (not evaluated, failed, queued) are skipped; so is the workspace when it
    only repeats a committed revision's metrics (same file content). Curves are not in that output: they stay None.
    """
    entries = []
    for top in exp_show:
        entries.append(top)
        for exp_range in top.get("experiments") or ():
            for rev in exp_range.get("revs") or ():
                entries.append({**rev, "name": rev.get("name") or exp_range.get("name")})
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
        runs.append(RunMetrics(name=name, reward=reward, seed=metrics.get("seed", params.get("seed")), eval=metrics))
    return runs


def aggregate_table_iii(runs: Sequence[RunMetrics], split: str = "train") -> dict:
    """Per reward and policy: each run's mean error, then the mean and t-interval over runs (seeds).

    ``split`` is ``train`` (eval.json's top level) or ``held_out``. Also aggregates the grasp success rate.
    Returns ``{reward: {"runs": n, "agent"|"oracle": {metric: seed_interval}}}``.
    """
    table: dict = {}
    for reward in sorted({r.reward for r in runs}):
        chosen = [r for r in runs if r.reward == reward]
        sections = [_split(r.eval, split) for r in chosen]
        pairs = [(s, s.get("oracle")) for s in sections if s is not None]
        row = {"runs": len(pairs), "seeds": sorted(r.seed for r in chosen if r.seed is not None)}
        for policy, pick in (("agent", 0), ("oracle", 1)):
            found = [p[pick] for p in pairs if p[pick] is not None]
            if not found:
                continue
            row[policy] = {m: seed_interval([f["reach"][m]["mean"] for f in found]) for m, _ in ERROR_METRICS}
            grasps = [f["grasp"]["success_rate"] for f in found if "grasp" in f]
            if grasps:
                row[policy]["grasp_success_rate"] = seed_interval(grasps)
        if row["runs"]:
            table[reward] = row
    return table


def _split(metrics: Mapping, split: str) -> Mapping | None:
    return metrics if split == "train" else metrics.get(split)


# ---------------------------------------------------------------------------------------------------------------
# Figures. Each takes plain data and a path, draws on its own Figure and saves a PNG.

def _save(fig: Figure, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=110, metadata={"Software": None})


def _reward_colour(reward: str) -> str:
    return {"dq": "tab:blue", "euler": "tab:orange"}.get(reward, "tab:gray")


def plot_training_reward(curves: Mapping[str, Sequence[TrainingCurve]], path: Path, *, window: int,
                         band: str = "minmax") -> None:
    """Fig. 3: smoothed episode return vs env step, one line per reward; a band over seeds when several.

    ``band`` is ``minmax`` (range over seeds) or ``std`` (mean ± one standard deviation over seeds).
    """
    fig = Figure(figsize=(7.0, 4.0))
    ax = fig.add_subplot()
    boundaries = []
    for reward, runs in sorted(curves.items()):
        colour = _reward_colour(reward)
        label = REWARD_LABELS.get(reward, reward)
        smoothed = [(c.steps, smoothed_curve(c, window)) for c in runs if len(c.steps)]
        if not smoothed:
            continue
        boundaries += [c.finetune_start_step for c in runs]
        if len(smoothed) == 1:
            ax.plot(*smoothed[0], color=colour, label=label)
            continue
        b = band_over_seeds(smoothed)
        low, high = (b["min"], b["max"]) if band == "minmax" else (b["mean"] - b["std"], b["mean"] + b["std"])
        ax.plot(b["step"], b["mean"], color=colour, label=f"{label} (mean of {len(smoothed)} seeds)")
        ax.fill_between(b["step"], low, high, color=colour, alpha=0.25, linewidth=0,
                        label=f"{label} {'min–max' if band == 'minmax' else '± std'} over seeds")
    if boundaries:
        ax.axvline(float(np.median(boundaries)), color="k", linestyle="--", linewidth=0.8, label="fine-tuning starts")
    ax.set_xlabel("env step (pre-training, then fine-tuning)")
    ax.set_ylabel(f"episode return (rolling mean of {window})")
    ax.set_title("Reward during training (cf. paper Fig. 3)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path)


def plot_table_iii(rows: Mapping[str, Mapping], path: Path) -> None:
    """Table III as bars: final linear and angle error with 95 % intervals, agent and oracle per reward.

    ``rows``: ``{reward: {"agent"|"oracle": {metric: {mean, ci95_low, ci95_high}}}}``; the paper's values
    are drawn beside as markers for every reward in :data:`PAPER_TABLE_III`.
    """
    rewards = sorted(set(rows) | set(PAPER_TABLE_III))
    fig = Figure(figsize=(8.0, 3.6))
    x = np.arange(len(rewards))
    width = 0.28
    for i, (metric, label) in enumerate(ERROR_METRICS):
        ax = fig.add_subplot(1, 2, i + 1)
        for j, (policy, hatch) in enumerate((("agent", None), ("oracle", "//"))):
            for k, reward in enumerate(rewards):
                entry = (rows.get(reward) or {}).get(policy, {}).get(metric)
                if entry is None:
                    continue
                mean = entry["mean"]
                err = [[max(mean - entry["ci95_low"], 0.0)], [max(entry["ci95_high"] - mean, 0.0)]]
                ax.bar(x[k] + (j - 0.5) * width, mean, width, yerr=err, capsize=3, hatch=hatch,
                       color=_reward_colour(reward), edgecolor="k", alpha=0.85 if policy == "agent" else 0.4,
                       label=f"ours: {policy}")
        paper = [PAPER_TABLE_III.get(r, {}).get(metric, math.nan) for r in rewards]
        ax.scatter(x + 1.5 * width, paper, marker="D", color="k", zorder=3, label="paper Table III")
        ax.set_xticks(x, [REWARD_LABELS.get(r, r) for r in rewards])
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
        ax.set_title(f"final {label} (95 % CI)", fontsize=10)
        handles, labels = ax.get_legend_handles_labels()
        unique = dict(zip(labels, handles))
        ax.legend(unique.values(), unique.keys(), fontsize=7)
    _save(fig, path)


def plot_grasp_success(metrics: Mapping, path: Path, *, confidence: float = 0.95) -> None:
    """Fig. 4: grasp success per object and overall, agent vs oracle; held-out objects in a second panel.

    Error bars are Wilson intervals over each bar's episodes. The paper's overall value for this run's
    reward is drawn as a marker (source: :data:`PAPER_GRASP_SOURCE`).
    """
    panels = [("trained objects", metrics)]
    if metrics.get("held_out"):
        panels.append(("held-out objects", metrics["held_out"]))
    fig = Figure(figsize=(max(6.0, 1.0 + 0.9 * sum(len(p.get("per_object", {})) + 1 for _, p in panels)), 4.0))
    reward = metrics.get("reward")
    for i, (title, section) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        labels = list(section.get("per_object", {})) + ["overall"]
        x = np.arange(len(labels))
        for j, (policy, colour) in enumerate((("agent", _reward_colour(reward)), ("oracle", "tab:gray"))):
            source = section if policy == "agent" else section.get("oracle")
            if not source:
                continue
            rates, lows, highs = [], [], []
            for label in labels:
                part = source if label == "overall" else source.get("per_object", {}).get(label, {})
                rate = part.get("grasp", {}).get("success_rate", math.nan)
                low, high = wilson_interval(rate, int(part.get("episodes", 0)), confidence)
                rates.append(rate)
                lows.append(rate - low if math.isfinite(low) else 0.0)
                highs.append(high - rate if math.isfinite(high) else 0.0)
            ax.bar(x + (j - 0.5) * 0.38, rates, 0.38, yerr=[lows, highs], capsize=2, color=colour, edgecolor="k",
                   label=f"{policy}" + (f" ({REWARD_LABELS.get(reward, reward)})" if policy == "agent" else ""))
        if reward in PAPER_GRASP_SUCCESS and i == 0:
            mean, spread = PAPER_GRASP_SUCCESS[reward]
            ax.errorbar([x[-1] + 0.45], [mean], yerr=[spread], fmt="D", color="k", capsize=3,
                        label="paper (authors' script)")
        ax.set_xticks(x, [lab.split("_", 1)[-1] for lab in labels], rotation=45, ha="right", fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("grasp success rate")
        ax.set_title(f"Manipulation task: {title}", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7)
    _save(fig, path)


def plot_validation(validations: Mapping[str, Mapping[str, np.ndarray]], finetune_start_step: float, path: Path) -> None:
    """Validation errors (final linear and angle error) vs env step, fine-tuning offset after pre-training."""
    fig = Figure(figsize=(7.0, 3.4))
    for i, (metric, label) in enumerate(ERROR_METRICS):
        ax = fig.add_subplot(1, 2, i + 1)
        for stage, marker in zip(TRAINING_STAGES, ("o", "s")):
            v = validations.get(stage)
            if v is None or not len(v["step"]):
                continue
            offset = finetune_start_step if stage == "finetune" else 0.0
            ax.plot(v["step"] + offset, v[metric], marker=marker, label=stage)
        ax.set_xlabel("env step")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Validation during training", fontsize=10)
    _save(fig, path)


# ---------------------------------------------------------------------------------------------------------------
# Provenance: git revision and the DVC lock's hashes of the inputs.

def git_revision(repo_root: Path, outputs: Sequence[str] = ("dvc.lock", "metrics", "reports")) -> dict:
    """``{"commit": sha or None, "dirty": bool or None}`` of the checkout at ``repo_root``.

    ``dirty`` counts changes to tracked files other than ``outputs``: during ``dvc repro`` the lock and the
    git-tracked metrics are rewritten by the stages themselves, which is not an uncommitted code change.
    """
    def git(*args):
        return subprocess.run(["git", "-C", str(repo_root), *args], capture_output=True, text=True, timeout=30)
    try:
        head = git("rev-parse", "HEAD")
        if head.returncode != 0:
            return {"commit": None, "dirty": None}
        status = git("status", "--porcelain", "--untracked-files=no", "--", ".", *(f":(exclude){o}" for o in outputs))
    except (OSError, subprocess.TimeoutExpired):
        return {"commit": None, "dirty": None}
    return {"commit": head.stdout.strip(), "dirty": bool(status.stdout.strip()) if status.returncode == 0 else None}


def _md5(path: Path) -> str:
    digest = hashlib.md5()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def lock_hashes(lock_path: Path, eval_json: Path, wanted: Sequence[str] = ("models/finetune", "metrics/eval.json")) -> list[dict]:
    """The md5 that ``dvc.lock`` records for each ``wanted`` path.

    Looked up first among the ``evaluate`` stage's deps and outs (the inputs this report's numbers came
    from), else among any stage's outs. Each item: ``{path, md5, role, matches}``; ``matches`` says whether
    ``metrics/eval.json`` on disk still has the recorded hash (None for folders). Empty without a lock.
    """
    lock_path = Path(lock_path)
    if not lock_path.exists():
        return []
    stages_ = (yaml.safe_load(lock_path.read_text()) or {}).get("stages") or {}
    candidates = [("evaluate", role) for role in ("deps", "outs")]
    candidates += [(name, "outs") for name in stages_ if name != "evaluate"]
    found = []
    for path in wanted:
        for stage, role in candidates:
            item = next((i for i in (stages_.get(stage) or {}).get(role) or () if i.get("path") == path), None)
            if item is None:
                continue
            matches = None
            if path == "metrics/eval.json" and Path(eval_json).is_file():
                matches = _md5(Path(eval_json)) == item.get("md5")
            found.append({"path": path, "md5": item.get("md5"), "role": f"{stage} {role[:-1]}", "matches": matches})
            break
    return found


# ---------------------------------------------------------------------------------------------------------------
# Markdown.

def _fmt(value: float, digits: int = 3) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def fmt_interval(entry: Mapping | None, digits: int = 3) -> str:
    """``mean ± half-width (n=…)`` of an eval.json / seed_interval entry."""
    if not entry:
        return "n/a"
    if entry["n"] < 2:  # one value has no interval; "± 0" would claim a certainty it doesn't have
        return f"{_fmt(entry['mean'], digits)} (n={entry['n']}, no interval)"
    half = (entry["ci95_high"] - entry["ci95_low"]) / 2
    return f"{_fmt(entry['mean'], digits)} ± {_fmt(half, digits)} (n={entry['n']})"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def table_iii_markdown(metrics: Mapping) -> str:
    """The paper's Table III beside this run's agent and oracle (mean ± 95 % CI half-width)."""
    reward = metrics["reward"]
    label = REWARD_LABELS.get(reward, reward)
    rows = []
    for metric, name in ERROR_METRICS:
        rows.append([name, _fmt(PAPER_TABLE_III["dq"][metric], 2), _fmt(PAPER_TABLE_III["euler"][metric], 2),
                     fmt_interval(metrics["reach"][metric]),
                     fmt_interval((metrics.get("oracle") or {}).get("reach", {}).get(metric))])
    return _table(["final error", "paper DQ", "paper Euler", f"ours: agent ({label})", "ours: oracle"], rows)


def reach_markdown(section: Mapping) -> str:
    """Errors and success rates of the agent and the oracle in one eval.json section."""
    oracle = section.get("oracle") or {}
    rows = []
    for metric, name in ERROR_METRICS:
        rows.append([name, fmt_interval(section["reach"][metric]), fmt_interval(oracle.get("reach", {}).get(metric))])
    for key in sorted(k for k in section["reach"] if k.startswith("success_")):
        rows.append([key.replace("_", " "), _fmt(section["reach"][key], 2), _fmt(oracle.get("reach", {}).get(key, math.nan), 2)])
    return _table(["metric", "agent", "oracle"], rows)


def grasp_markdown(section: Mapping) -> str:
    """Grasp success per object and overall, agent and oracle, with episode counts."""
    oracle = section.get("oracle") or {}
    rows = []
    for object_id, part in sorted(section.get("per_object", {}).items()):
        o = oracle.get("per_object", {}).get(object_id, {})
        rows.append([f"`{object_id}`", str(part.get("episodes", "")), _fmt(part.get("grasp", {}).get("success_rate", math.nan), 2),
                     _fmt(o.get("grasp", {}).get("success_rate", math.nan), 2)])
    rows.append(["**overall**", str(section.get("episodes", "")), _fmt(section.get("grasp", {}).get("success_rate", math.nan), 2),
                 _fmt(oracle.get("grasp", {}).get("success_rate", math.nan), 2)])
    return _table(["object", "episodes", "agent", "oracle"], rows)


def validation_markdown(summaries: Mapping[str, Mapping]) -> str:
    """The best validated checkpoint of each training stage (summary.json's ``best``)."""
    rows = []
    for stage in TRAINING_STAGES:
        summary = summaries.get(stage)
        best = (summary or {}).get("best")
        if not best:
            rows.append([stage, "n/a", "", "", "", "", ""])
            continue
        rows.append([stage, str(summary.get("steps", "")), str(best["step"]), _fmt(best["mean_return"], 2),
                     _fmt(best["linear_error_m"]), _fmt(best["angle_error_rad"]),
                     _fmt(best.get("success_pose", math.nan), 2)])
    return _table(["stage", "steps", "best checkpoint step", "mean return", "linear error (m)", "angle error (rad)",
                   "pose success"], rows)


def params_yaml_block(params: Mapping, sections: Sequence[str]) -> str:
    """The chosen top-level sections of the params, as a YAML code block."""
    chosen = {k: _plain(params[k]) for k in sections if k in params}
    return "```yaml\n" + yaml.safe_dump(chosen, sort_keys=False, default_flow_style=False) + "```"


def _plain(value):
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def params_as_dict(params) -> dict:
    """A validated ``dqpipe.config.Params`` (or an already parsed mapping) as plain YAML-able data."""
    return _plain(dataclasses.asdict(params)) if dataclasses.is_dataclass(params) else _plain(params)


def render_report_markdown(metrics: Mapping, summaries: Mapping[str, Mapping], params: Mapping, *,
                           revision: Mapping, hashes: Sequence[Mapping], params_sections: Sequence[str],
                           figures_subdir: str = "figures") -> str:
    """``report.md`` of one run: every number comes from ``metrics`` (eval.json) and ``summaries``."""
    reward = metrics["reward"]
    label = REWARD_LABELS.get(reward, reward)
    fig = lambda key: f"{figures_subdir}/{FIGURES[key]}"  # noqa: E731
    out = [f"# dqpipe report: {label} reward, seed {metrics.get('seed')}", ""]
    out += ["Reproduction of Frau-Alfaro et al., *Robotic approach trajectory using Reinforcement Learning with Dual "
            "Quaternions*. Generated by the DVC `report` stage from `metrics/` only; do not edit by hand.", ""]
    if params.get("reward") not in (None, reward):
        out += [f"> **Stale metrics:** params say `reward: {params['reward']}` but `metrics/eval.json` was produced "
                f"with `{reward}`: run `dvc repro`.", ""]
    out += [f"Evaluation: {metrics['episodes']} episodes from episode seed {metrics.get('episode_seed')}, "
            f"model `{metrics.get('model')}`. Intervals are 95 % t-intervals of the mean (± half-width).", ""]
    out += ["## Reach task: final error (paper Table III)", "", table_iii_markdown(metrics), "",
            "Paper values: Frau-Alfaro et al., Table III (their \"Linear reward agent\" row is the Euler baseline). "
            "The oracle is the scripted controller that steers with the true target on the same episodes.", "",
            f"![Table III]({fig('table_iii')})", "", "### All reach metrics (trained objects)", "",
            reach_markdown(metrics), ""]
    out += ["## Manipulation task: grasp success (paper Fig. 4)", "", grasp_markdown(metrics), ""]
    paper_lines = [f"{REWARD_LABELS[r]} ≈ {m:.2f} ± {s:.2f}" for r, (m, s) in PAPER_GRASP_SUCCESS.items()]
    out += ["For context, the paper's grasp success (source: " + PAPER_GRASP_SOURCE + "): " + " vs ".join(paper_lines) + ".", "",
            f"![Grasp success]({fig('grasp_success')})", ""]
    held_out = metrics.get("held_out")
    out += ["## Held-out objects (never trained on)", ""]
    if held_out:
        out += [reach_markdown(held_out), "", grasp_markdown(held_out), ""]
    else:
        out += ["No held-out evaluation in `metrics/eval.json`.", ""]
    out += ["## Training", "", f"![Reward during training]({fig('training_reward')})", "",
            "### Validation (best checkpoint: highest pose success, then lowest linear error)", "",
            validation_markdown(summaries), "", f"![Validation]({fig('validation')})", ""]
    out += ["## Provenance", ""]
    commit = revision.get("commit")
    if commit:
        state = {True: " (working tree **dirty**: uncommitted changes besides pipeline outputs)", False: " (clean)"}
        out += [f"- git revision: `{commit}`" + state.get(revision.get("dirty"), "")]
    else:
        out += ["- git revision: unknown (not a git checkout)"]
    if hashes:
        for h in hashes:
            state = "" if h["matches"] is None else (" (matches the file)" if h["matches"] else " (**differs** from the file: re-run `dvc repro`)")
            out += [f"- dvc.lock, {h['role']} `{h['path']}`: md5 `{h['md5']}`{state}"]
    else:
        out += ["- dvc.lock: no entry for the inputs (run `dvc repro evaluate` to record their hashes)"]
    out += ["", "### Parameters", "", params_yaml_block(params, params_sections), ""]
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------------------------
# Entry points.

def build_report(metrics_dir: Path, out_dir: Path, params, *, repo_root: Path = Path("."),
                 lock_path: Path | None = None, smoothing_window: int = 20,
                 params_sections: Sequence[str] = DEFAULT_PARAMS_SECTIONS, figures_subdir: str = "figures") -> Path:
    """Write ``out_dir/report.md`` and ``out_dir/<figures_subdir>/*.png`` atomically; return the report path.

    ``params``: the validated ``Params`` (or a parsed params mapping) the run used; ``smoothing_window``:
    episodes in Fig. 3's rolling mean. Every input is read before anything is written, so a missing metrics
    file raises AssetError (naming the stage to run) and leaves an older report untouched.
    """
    metrics_dir, out_dir = Path(metrics_dir), Path(out_dir)
    metrics = read_evaluation(metrics_dir)
    curve = read_training_curve(metrics_dir)
    validations = {s: read_validation(metrics_dir, s) for s in TRAINING_STAGES}
    summaries = {s: read_json(metrics_dir / s / "summary.json", s) for s in TRAINING_STAGES}
    params_dict = params_as_dict(params)
    revision = git_revision(repo_root)
    hashes = lock_hashes(lock_path if lock_path is not None else Path(repo_root) / "dvc.lock", metrics_dir / "eval.json")
    text = render_report_markdown(metrics, summaries, params_dict, revision=revision, hashes=hashes,
                                  params_sections=params_sections, figures_subdir=figures_subdir)
    with atomic_dir(out_dir) as tmp:
        figures = tmp / figures_subdir
        figures.mkdir(parents=True)
        plot_training_reward({metrics["reward"]: [curve]}, figures / FIGURES["training_reward"], window=smoothing_window)
        plot_table_iii({metrics["reward"]: {"agent": metrics["reach"], "oracle": (metrics.get("oracle") or {}).get("reach", {})}},
                       figures / FIGURES["table_iii"])
        plot_grasp_success(metrics, figures / FIGURES["grasp_success"])
        plot_validation(validations, curve.finetune_start_step, figures / FIGURES["validation"])
        (tmp / "report.md").write_text(text)
    return out_dir / "report.md"


def aggregate_markdown(table: Mapping, held_out: Mapping, runs: Sequence[RunMetrics], figures_subdir: str,
                       with_curves: bool) -> str:
    """``report.md`` of several runs: Table III and grasp success with t-intervals over seeds."""
    out = ["# dqpipe aggregate report: DQ vs Euler over seeds", "",
           "Each run's mean over its evaluation episodes, then the mean over runs with a 95 % t-interval over runs "
           "(± half-width, n = runs). Generated by `python -m dqpipe.report aggregate`; do not edit by hand.", ""]
    for title, tab in (("Table III: final error, trained objects", table), ("Held-out objects", held_out)):
        if not tab:
            continue
        out += [f"## {title}", ""]
        rows = []
        for metric, name in ERROR_METRICS:
            for reward in ("dq", "euler"):
                rows.append([name, REWARD_LABELS[reward], _fmt(PAPER_TABLE_III[reward][metric], 2) if tab is table else "",
                             fmt_interval(tab.get(reward, {}).get("agent", {}).get(metric)),
                             fmt_interval(tab.get(reward, {}).get("oracle", {}).get(metric))])
        for reward in ("dq", "euler"):
            paper = PAPER_GRASP_SUCCESS[reward]
            rows.append(["grasp success", REWARD_LABELS[reward], f"≈ {paper[0]:.2f} ± {paper[1]:.2f} †" if tab is table else "",
                         fmt_interval(tab.get(reward, {}).get("agent", {}).get("grasp_success_rate"), 2),
                         fmt_interval(tab.get(reward, {}).get("oracle", {}).get("grasp_success_rate"), 2)])
        out += [_table(["metric", "reward", "paper", "ours: agent", "ours: oracle"], rows), ""]
    out += ["Paper errors: Frau-Alfaro et al., Table III. † " + PAPER_GRASP_SOURCE + ".", "",
            f"![Table III]({figures_subdir}/{FIGURES['table_iii']})", ""]
    if with_curves:
        out += [f"![Reward during training]({figures_subdir}/{FIGURES['training_reward']})", ""]
    out += ["## Runs", "", _table(["run", "reward", "seed", "episodes"],
                                  [[r.name, r.reward, str(r.seed), str(r.eval.get("episodes"))] for r in runs]), ""]
    return "\n".join(out)


def build_aggregate(runs: Sequence[RunMetrics], out_dir: Path, *, smoothing_window: int = 20, band: str = "minmax",
                    figures_subdir: str = "figures") -> Path:
    """Write the multi-seed report (``report.md``, ``aggregate.json``, figures) atomically to ``out_dir``."""
    if not runs:
        raise DqpipeError("no evaluated runs to aggregate: pass --runs DIR... or --experiments exp.json with metrics/eval.json")
    table = aggregate_table_iii(runs, "train")
    held_out = aggregate_table_iii(runs, "held_out")
    curves: dict[str, list[TrainingCurve]] = {}
    for r in runs:
        if r.curve is not None:
            curves.setdefault(r.reward, []).append(r.curve)
    out_dir = Path(out_dir)
    with atomic_dir(out_dir) as tmp:
        figures = tmp / figures_subdir
        figures.mkdir(parents=True)
        plot_table_iii(table, figures / FIGURES["table_iii"])
        if curves:
            plot_training_reward(curves, figures / FIGURES["training_reward"], window=smoothing_window, band=band)
        write_json_atomic(tmp / "aggregate.json", {"train": table, "held_out": held_out,
                                                   "runs": [{"name": r.name, "reward": r.reward, "seed": r.seed} for r in runs]})
        (tmp / "report.md").write_text(aggregate_markdown(table, held_out, runs, figures_subdir, bool(curves)))
    return out_dir / "report.md"


RUN_TABLE_COLUMNS = (
    "run", "reward", "reward_form", "encoder", "seed", "steps",
    "linear_error_m", "angle_error_rad", "success_20mm", "grasp_success",
    "blind_linear_error_m", "blind_angle_error_rad", "do_nothing_linear_error_m", "oracle_linear_error_m",
    "shuffled_images_linear_error_m", "shuffled_images_angle_error_rad", "best_validation_linear_error_m",
    "final_validation_linear_error_m", "wall_time_s",
)


def run_table_row(run_dir: Path) -> dict:
    """One row of a results table from a run folder (``metrics/`` and ``params.yaml`` of a real run)."""
    run_dir = Path(run_dir)
    metrics = read_evaluation(run_dir / "metrics")
    raw = yaml.safe_load((run_dir / "params.yaml").read_text()) if (run_dir / "params.yaml").exists() else {}
    if not raw:
        raise AssetError(f"{run_dir}/params.yaml not found: copy the run's params.yaml beside its metrics/")
    mean = lambda section, key: section["reach"][key]["mean"]  # noqa: E731
    summaries = [read_json(run_dir / "metrics" / stage / "summary.json", stage) for stage in ("pretrain", "finetune")]
    validation = read_validation(run_dir / "metrics", "pretrain")
    baselines, ablation = metrics.get("baselines", {}), metrics.get("ablation", {})
    shuffled = ablation.get("shuffled_images")
    return {
        "run": run_dir.name, "reward": raw["reward"], "reward_form": raw.get("reward_form", "eq9"),
        "encoder": raw["sac"].get("encoder", "critic"), "seed": raw["seed"],
        "steps": sum(int(s["steps"]) for s in summaries),
        "linear_error_m": mean(metrics, "linear_error_m"), "angle_error_rad": mean(metrics, "angle_error_rad"),
        "success_20mm": metrics["reach"]["success_20mm"], "grasp_success": metrics["grasp"]["success_rate"],
        "blind_linear_error_m": mean(baselines["blind"], "linear_error_m") if "blind" in baselines else "",
        "blind_angle_error_rad": mean(baselines["blind"], "angle_error_rad") if "blind" in baselines else "",
        "do_nothing_linear_error_m": mean(baselines["do_nothing"], "linear_error_m") if "do_nothing" in baselines else "",
        "oracle_linear_error_m": mean(metrics["oracle"], "linear_error_m"),
        "shuffled_images_linear_error_m": mean(shuffled, "linear_error_m") if shuffled else "",
        "shuffled_images_angle_error_rad": mean(shuffled, "angle_error_rad") if shuffled else "",
        "best_validation_linear_error_m": float(np.min(validation["linear_error_m"])),
        "final_validation_linear_error_m": float(validation["linear_error_m"][-1]),
        "wall_time_s": round(sum(float(s.get("wall_seconds_this_session", 0.0)) for s in summaries), 1),
    }


def write_run_table(run_dirs: Sequence[Path], out_csv: Path) -> list[dict]:
    """``table.csv``: one row per run folder, in the order given (columns: :data:`RUN_TABLE_COLUMNS`)."""
    from dqpipe.io import write_text_atomic

    rows = [run_table_row(d) for d in run_dirs]
    if not rows:
        raise DqpipeError("no runs: pass --runs DIR... (each with metrics/ and params.yaml)")
    lines = [",".join(RUN_TABLE_COLUMNS)]
    for row in rows:
        lines.append(",".join(f"{row[c]:.4f}" if isinstance(row[c], float) else str(row[c]) for c in RUN_TABLE_COLUMNS))
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_csv, "\n".join(lines) + "\n")
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dqpipe.report aggregate --runs DIR... [--experiments exp.json] --out DIR``, or
    ``python -m dqpipe.report table --runs DIR... --out table.csv``."""
    parser = argparse.ArgumentParser(prog="python -m dqpipe.report", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    agg = sub.add_parser("aggregate", help="Fig. 3 and Table III over several runs (seeds) per reward")
    agg.add_argument("--runs", nargs="*", default=[], type=Path, help="run folders, each holding metrics/ and params.yaml")
    agg.add_argument("--experiments", type=Path, help="output of `dvc exp show --json` (Table III only: no curves)")
    agg.add_argument("--out", type=Path, default=Path("reports/aggregate"))
    agg.add_argument("--window", type=int, default=20, help="episodes in the rolling mean of Fig. 3")
    agg.add_argument("--band", choices=("minmax", "std"), default="minmax", help="band over seeds in Fig. 3")
    tab = sub.add_parser("table", help="one row per run: errors beside blind, shuffled images and validation")
    tab.add_argument("--runs", nargs="+", type=Path, required=True, help="run folders, each holding metrics/ and params.yaml")
    tab.add_argument("--out", type=Path, required=True, help="the CSV to write")
    args = parser.parse_args(argv)

    if args.command == "table":
        def table() -> None:
            rows = write_run_table(args.runs, args.out)
            print(f"report: {len(rows)} runs -> {args.out}")

        return exit_status(table)

    def aggregate() -> None:
        runs = [load_run(d) for d in args.runs]
        if args.experiments is not None:
            try:
                exp_show = json.loads(args.experiments.read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                raise DqpipeError(f"{args.experiments} is not readable JSON: write it with `dvc exp show --json > {args.experiments}`") from None
            runs += runs_from_exp_show(exp_show)
        path = build_aggregate(runs, args.out, smoothing_window=args.window, band=args.band)
        print(f"report: {len(runs)} runs -> {path}")

    return exit_status(aggregate)


if __name__ == "__main__":
    raise SystemExit(main())
