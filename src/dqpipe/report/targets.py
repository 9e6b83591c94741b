"""A grid's targets, checked from its runs: each a bound on the mean over one configuration's runs of one reward.

A targets file (YAML) is a list; each entry names the runs it concerns and the bounds their mean must meet::

    - reward_form: progress        # the runs of this reward form ...
      reward: dq                   # ... and this reward (every configuration group that has such runs)
      seeds: 3                     # how many runs the target asks the mean over
      measures:
        linear_error_m: {at_most: 0.02}      # metres, the agent's mean over its episodes, then over runs
        angle_error_rad: {at_most: 0.10}     # radians
        grasp_success_rate: {at_least: 0.90}
        wall_time_s: {at_most: 3600}         # seconds: training (every session) plus evaluation
    - reward_form: progress
      reward: dq
      seeds: 3
      split: held_out              # train (the default) or held_out; wall_time_s is the whole run's, of no split
      measures:
        linear_error_m: {at_most: 0.05}

The report writes, per target and configuration, the mean over its runs, each run's value, whether the mean
meets the bound, and for an error how many of each run's episodes meet it (its spread, which a mean hides).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from dqpipe.config import REWARDS, REWARD_FORMS, REWARD_LABELS, load_yaml
from dqpipe.errors import ConfigError
from dqpipe.report.configurations import ConfigurationGroup
from dqpipe.report.inputs import RunMetrics, read_csv_columns
from dqpipe.report.markdown import _table
from dqpipe.report.per_object import SPLITS
from dqpipe.report.statistics import agent_value

MEASURES = {"linear_error_m": ("linear error", "m"), "angle_error_rad": ("angle error", "rad"),
            "grasp_success_rate": ("grasp success", ""), "wall_time_s": ("wall time of one run", "s")}
"""The measures a target can bound: key -> (name, unit)."""
EPISODE_MEASURES = ("linear_error_m", "angle_error_rad")
"""The measures ``eval_episodes.csv`` holds per episode (columns of the same names)."""
BOUNDS = {"at_most": "≤", "at_least": "≥"}


@dataclasses.dataclass(frozen=True)
class Target:
    """One bound on one measure's mean over the runs of ``reward`` under ``reward_form``."""

    reward_form: str
    reward: str
    measure: str
    bound: str
    """``at_most`` or ``at_least``."""
    value: float
    seeds: int
    """The runs the mean is asked over: fewer are reported as fewer."""
    split: str = "train"

    def met_by(self, mean: float) -> bool:
        return mean <= self.value if self.bound == "at_most" else mean >= self.value


def read_targets(path: str | Path) -> tuple[Target, ...]:
    """The targets of a YAML file (module docstring); ConfigError, one line naming the fix, on any problem."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"targets file {path} not found: pass an existing YAML file to --targets, or leave it out")
    entries = load_yaml(path)
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{path} holds no list of targets: write `- reward_form: ...` entries (python -m dqpipe.report"
                          " aggregate --help, or dqpipe.report.targets' docstring)")
    targets = []
    for number, entry in enumerate(entries, start=1):
        where = f"{path} entry {number}"
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{where} is a {type(entry).__name__}, not a mapping: give reward_form, reward, seeds and measures")
        unknown = set(entry) - {"reward_form", "reward", "seeds", "split", "measures"}
        if unknown:
            raise ConfigError(f"{where} has unknown keys {sorted(unknown)}: use reward_form, reward, seeds, split, measures")
        reward_form, reward = entry.get("reward_form"), entry.get("reward")
        if reward_form not in REWARD_FORMS:
            raise ConfigError(f"{where}: reward_form {reward_form!r} is not one of {', '.join(REWARD_FORMS)}")
        if reward not in REWARDS:
            raise ConfigError(f"{where}: reward {reward!r} is not one of {', '.join(REWARDS)}")
        seeds, split = entry.get("seeds", 1), entry.get("split", "train")
        if not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1:
            raise ConfigError(f"{where}: seeds {seeds!r} is not a whole number >= 1 (the runs the mean is asked over)")
        if split not in SPLITS:
            raise ConfigError(f"{where}: split {split!r} is not one of {', '.join(SPLITS)}")
        measures = entry.get("measures")
        if not isinstance(measures, Mapping) or not measures:
            raise ConfigError(f"{where} has no measures: give e.g. `measures: {{linear_error_m: {{at_most: 0.02}}}}`")
        for measure, bound in measures.items():
            if measure not in MEASURES:
                raise ConfigError(f"{where}: measure {measure!r} is not one of {', '.join(MEASURES)}")
            if measure == "wall_time_s" and "split" in entry:
                raise ConfigError(f"{where}: wall_time_s is the whole run's, of no split: put it in an entry without split")
            if (not isinstance(bound, Mapping) or len(bound) != 1 or next(iter(bound)) not in BOUNDS
                    or not _number(next(iter(bound.values())))):
                raise ConfigError(f"{where}: {measure}: {bound!r} is not one bound: write {{at_most: NUMBER}} or "
                                  "{at_least: NUMBER}")
            (kind, value), = bound.items()
            targets.append(Target(reward_form, reward, measure, kind, float(value), seeds, split))
    return tuple(targets)


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def run_value(run: RunMetrics, target: Target) -> float | None:
    """One run's figure of ``target.measure`` (None where the run has none)."""
    if target.measure == "wall_time_s":
        return run.wall_time_s
    value = agent_value(run, target.measure, target.split)
    return float(value) if _number(value) else None


def episodes_within(run: RunMetrics, target: Target) -> tuple[int, int] | None:
    """(episodes that meet ``target``'s bound, episodes) of the run's agent on the target's split, from its
    ``eval_episodes.csv``; None for a measure with no per-episode value, or a run without the file. A damaged file
    is an AssetError naming it and its line."""
    if target.measure not in EPISODE_MEASURES or run.metrics_dir is None:
        return None
    path = run.metrics_dir / "eval_episodes.csv"
    if not path.is_file():
        return None
    values = read_csv_columns(path, "evaluate", (target.measure,),
                              where={"policy": "agent", "split": target.split})[target.measure]
    return (sum(target.met_by(float(v)) for v in values), len(values)) if len(values) else None


def check_targets(targets: Sequence[Target], groups: Sequence[ConfigurationGroup]) -> list[dict]:
    """Each target against each configuration group of its reward form that has runs of its reward: the mean over
    those runs with a value, each run's value, whether the mean meets the bound (``met``) and whether it stands on
    as many runs as the target asks for (``enough_runs``). A target that no group has runs for is one result
    with no runs (``configuration`` None), so that it is never silently left out."""
    results = []
    for target in targets:
        found = []
        for group in groups:
            runs = [r for r in group.runs if r.reward == target.reward]
            if group.reward_form != target.reward_form or not runs:
                continue
            measured = [(r, v) for r in runs for v in [run_value(r, target)] if v is not None]
            mean = float(np.mean([v for _, v in measured])) if measured else math.nan
            found.append({
                "configuration": group.label, "runs_of_reward": len(runs),
                "runs": [{"name": r.name, "seed": r.seed, "value": v, "episodes_within": episodes_within(r, target)}
                         for r, v in measured],
                "mean": mean, "met": bool(measured) and target.met_by(mean),
                "enough_runs": len(measured) >= target.seeds})
        for result in found or [{"configuration": None, "runs_of_reward": 0, "runs": [], "mean": math.nan,
                                 "met": False, "enough_runs": False}]:
            results.append({"reward": target.reward, "reward_form": target.reward_form, "split": target.split,
                            "measure": target.measure, "bound": target.bound, "value": target.value,
                            "seeds_asked": target.seeds, **result})
    return results


def _figure(measure: str, value: float) -> str:
    if not math.isfinite(value):
        return "n/a"
    if measure == "wall_time_s":
        return f"{value:.0f}"
    return f"{value:.2f}" if measure == "grasp_success_rate" else f"{value:.3f}"


def targets_markdown(results: Sequence[Mapping]) -> list[str]:
    """The targets section of ``report.md``: one row per target and configuration."""
    if not results:
        return []
    rows = []
    for r in results:
        name, unit = MEASURES[r["measure"]]
        split = "" if r["split"] == "train" else ", held-out objects"
        target = f"{REWARD_LABELS.get(r['reward'], r['reward'])} {name}{split} {BOUNDS[r['bound']]} " \
                 f"{_figure(r['measure'], r['value'])}{' ' + unit if unit else ''}"
        n = len(r["runs"])
        runs = f"{n} of {r['seeds_asked']}" if n < r["seeds_asked"] else str(n)
        if 0 < n < r["runs_of_reward"]:  # a run without the figure (its time not recorded) is left out, and said so
            runs += f" ({r['runs_of_reward'] - n} more not measured)"
        each = ", ".join(f"{_figure(r['measure'], run['value'])} (seed {run['seed']})" for run in r["runs"]) or "—"
        within = [run["episodes_within"] for run in r["runs"]]
        within_text = ", ".join(f"{k}/{m}" for k, m in within) if within and all(within) else "—"
        if not n:  # no run of it here, or runs that do not record the measure (a wall time before a357cde)
            verdict = "not measured: its runs do not record it" if r["runs_of_reward"] else "no runs"
        else:
            verdict = "met" if r["met"] else "**missed**"
            if not r["enough_runs"]:
                verdict += f" (on {n} of the {r['seeds_asked']} runs it asks for)"
        configuration = r["configuration"] or f"{r['reward_form']}: none here"
        rows.append([target, configuration, runs, _figure(r["measure"], r["mean"]), each, within_text, verdict])
    return ["## Targets", "",
            "Each target bounds the mean over a configuration's runs of one reward; \"episodes within\" counts each "
            "run's evaluation episodes that meet the bound themselves (the spread a mean hides).", "",
            _table(["target", "configuration", "runs", "mean over runs", "each run", "episodes within (each run)",
                    "verdict"], rows), ""]
