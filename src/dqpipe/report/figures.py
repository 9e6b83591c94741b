"""Figures. Each takes plain data and a path, draws on its own ``matplotlib.figure.Figure`` (Agg, no pyplot
state) and saves a PNG."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from dqpipe.config import REWARD_COLOURS, REWARD_LABELS
from dqpipe.report.inputs import (
    ERROR_METRICS, METRIC_RANGES, POLICY_LABELS, TRAINING_STAGES, TrainingCurve, episode_count,
)
from dqpipe.report.paper import PAPER_GRASP_SUCCESS, PAPER_TABLE_III
from dqpipe.report.statistics import band_over_seeds, runs_interval, smoothed_curve, wilson_entry, wilson_interval

FIGURES = {
    "training_reward": "training_reward.png",
    "table_iii": "table_iii.png",
    "grasp_success": "grasp_success.png",
    "validation": "validation.png",
}


# ---------------------------------------------------------------------------------------------------------------
# Figures. Each takes plain data and a path, draws on its own Figure and saves a PNG.

def _save(fig: Figure, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=110, metadata={"Software": None})


def _reward_colour(reward: str) -> str:
    return REWARD_COLOURS.get(reward, "tab:gray")


def error_bar_lengths(mean: float, low: float, high: float, metric: str) -> tuple[float, float]:
    """Lengths below and above ``mean`` of the interval [low, high] clipped to the values ``metric`` can take
    (:data:`~dqpipe.report.inputs.METRIC_RANGES`): a t-interval over two or three seeds can reach past them."""
    floor, ceiling = METRIC_RANGES[metric]
    return max(mean - max(low, floor), 0.0), max(min(high, ceiling) - mean, 0.0)


def interval_error_bar(entry: Mapping, metric: str) -> list[list[float]] | None:
    """Matplotlib ``yerr`` of a :func:`dqpipe.stats.interval` entry (over seeds or over episodes), clipped to the
    metric's range; None (no bar) for one value, which has no interval (a zero-length bar would claim certainty)."""
    if entry["n"] < 2:
        return None
    below, above = error_bar_lengths(entry["mean"], entry["ci95_low"], entry["ci95_high"], metric)
    return [[below], [above]]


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
    """Table III as bars: final linear and angle error with the entries' 95 % intervals (over seeds in the
    aggregate report, over episodes in one run's; none for a single value), agent and oracle per reward.

    ``rows``: ``{reward: {policy: {metric: {mean, ci95_low, ci95_high}}}}`` with the policies of
    :data:`~dqpipe.report.inputs.POLICY_LABELS` (agent, camera check, baselines, oracle); the paper's values
    are drawn beside as markers for every reward in :data:`PAPER_TABLE_III`.
    """
    rewards = sorted(set(rows) | set(PAPER_TABLE_III))
    policies = [p for p in POLICY_LABELS if any(p in (rows.get(r) or {}) for r in rewards)]
    fig = Figure(figsize=(9.0, 3.8))
    x = np.arange(len(rewards))
    width = 0.8 / (len(policies) + 1)
    hatches = {"agent": None, "shuffled_images": "xx", "do_nothing": "..", "blind": "\\\\", "oracle": "//"}
    for i, (metric, label) in enumerate(ERROR_METRICS):
        ax = fig.add_subplot(1, 2, i + 1)
        for j, policy in enumerate(policies):
            for k, reward in enumerate(rewards):
                entry = (rows.get(reward) or {}).get(policy, {}).get(metric)
                if entry is None:
                    continue
                ax.bar(x[k] - 0.4 + (j + 0.5) * width, entry["mean"], width, yerr=interval_error_bar(entry, metric),
                       capsize=2, hatch=hatches.get(policy), color=_reward_colour(reward), edgecolor="k",
                       alpha=0.85 if policy == "agent" else 0.35,
                       label=f"ours: {POLICY_LABELS[policy]}")
        paper = [PAPER_TABLE_III.get(r, {}).get(metric, math.nan) for r in rewards]
        ax.scatter(x - 0.4 + (len(policies) + 0.5) * width, paper, marker="D", color="k", zorder=3, label="paper Table III")
        ax.set_xticks(x, [REWARD_LABELS.get(r, r) for r in rewards])
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(axis="y", alpha=0.3)
        ax.set_title(f"final {label} (95 % CI, clipped to its range)", fontsize=10)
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
                low, high = wilson_interval(rate, episode_count(part), confidence)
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


def plot_grasp_per_object_over_seeds(runs_by_reward: Mapping[str, Sequence], path: Path, *, title: str = "") -> None:
    """Fig. 4 over seeds: grasp success per object and overall, one bar per reward and the oracle, trained
    objects and (where evaluated) held-out objects in a second panel.

    ``runs_by_reward``: ``{reward: [RunMetrics, ...]}``. A bar is the mean over the reward's runs of each
    run's rate; its error bar the 95 % t-interval over runs (clipped to [0, 1]), or with one run, or where every
    run measured the same rate, the Wilson interval over one run's episodes (:func:`runs_interval`). The oracle
    does not learn: its bar is the mean over every run.
    """
    splits = [("trained objects", "train")]
    if any(r.eval.get("held_out") for runs in runs_by_reward.values() for r in runs):
        splits.append(("held-out objects", "held_out"))

    def section(run, split):
        return run.eval if split == "train" else run.eval.get("held_out")

    def rate_and_count(part):
        return (part or {}).get("grasp", {}).get("success_rate"), episode_count(part or {})

    def bar(parts):
        """Mean and (low, high) error-bar lengths of the rates of ``parts`` (one per run)."""
        found = [(r, n) for r, n in map(rate_and_count, parts) if r is not None]
        if not found:
            return math.nan, (0.0, 0.0)
        rates = [r for r, _ in found]
        over_episodes = wilson_entry(rates[0], found[0][1])
        entry = over_episodes if len(rates) == 1 else runs_interval(rates, over_episodes)
        return entry["mean"], error_bar_lengths(entry["mean"], entry["ci95_low"], entry["ci95_high"], "success_rate")

    rewards = sorted(runs_by_reward)
    labels_per_split = []
    for _, split in splits:
        objects = sorted({o for runs in runs_by_reward.values() for r in runs
                          for o in (section(r, split) or {}).get("per_object", {})})
        labels_per_split.append(objects + ["overall"])
    fig = Figure(figsize=(max(6.0, 1.0 + 0.35 * (len(rewards) + 1) * sum(map(len, labels_per_split))), 4.2))
    width = 0.8 / (len(rewards) + 1)
    for i, ((panel, split), labels) in enumerate(zip(splits, labels_per_split)):
        ax = fig.add_subplot(1, len(splits), i + 1)
        x = np.arange(len(labels))
        series = [(REWARD_LABELS.get(rw, rw) + f" (n={len(runs_by_reward[rw])})", _reward_colour(rw),
                   lambda run, split=split: section(run, split), runs_by_reward[rw]) for rw in rewards]
        every_run = [r for rw in rewards for r in runs_by_reward[rw]]
        series.append(("oracle", "tab:gray", lambda run, split=split: (section(run, split) or {}).get("oracle"), every_run))
        for j, (name, colour, pick, runs) in enumerate(series):
            means, errors = [], ([], [])
            for label in labels:
                parts = [pick(r) if label == "overall" else (pick(r) or {}).get("per_object", {}).get(label) for r in runs]
                mean, (low, high) = bar(parts)
                means.append(mean)
                errors[0].append(low)
                errors[1].append(high)
            ax.bar(x - 0.4 + (j + 0.5) * width, means, width, yerr=errors, capsize=2, color=colour, edgecolor="k",
                   label=name)
        ax.set_xticks(x, [lab.split("_", 1)[-1] for lab in labels], rotation=45, ha="right", fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("grasp success rate")
        ax.set_title(f"Grasp success: {panel}" + (f", {title}" if title else ""), fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7)
    _save(fig, path)
