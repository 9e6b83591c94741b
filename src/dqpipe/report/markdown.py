"""The markdown of the reports: tables, intervals, the params block."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import yaml

from dqpipe import compute_record
from dqpipe.config import REWARD_LABELS
from dqpipe.report.figures import FIGURES
from dqpipe.report.inputs import (
    POLICY_LABELS, TRAINING_STAGES, episode_count, policy_sections, reported_error_metrics,
)
from dqpipe.report.paper import PAPER_GRASP_SOURCE, PAPER_GRASP_SUCCESS, PAPER_TABLE_III

DEFAULT_PARAMS_SECTIONS = ("seed", "reward", "reward_form", "objects", "env", "reward_params", "sac", "pretrain", "finetune", "evaluate")


# ---------------------------------------------------------------------------------------------------------------
# Markdown.

def _fmt(value: float, digits: int = 3) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def fmt_interval(entry: Mapping | None, digits: int = 3) -> str:
    """``mean ± half-width (n=…)`` of an eval.json / seed_interval entry; ``mean [low, high] (…)`` of a Wilson
    interval or of one clipped to its measure's range (both asymmetric); and for an entry over one run's episodes that every run measured alike
    (:func:`dqpipe.report.statistics.runs_interval`), the episodes and runs it stands on."""
    if not entry:
        return "n/a"
    if entry["n"] < 2:  # one value has no interval; "± 0" would claim a certainty it doesn't have
        return f"{_fmt(entry['mean'], digits)} (n={entry['n']}, no interval)"
    if entry.get("interval") == "wilson" or entry.get("clipped"):  # asymmetric: no one half-width
        value = f"{_fmt(entry['mean'], digits)} [{_fmt(entry['ci95_low'], digits)}, {_fmt(entry['ci95_high'], digits)}]"
    else:
        value = f"{_fmt(entry['mean'], digits)} ± {_fmt((entry['ci95_high'] - entry['ci95_low']) / 2, digits)}"
    if entry.get("over") == "episodes":
        runs = "one run" if entry["runs"] == 1 else f"the same in all {entry['runs']} runs"
        return f"{value} ({entry['n']} episodes; {runs})"
    return f"{value} (n={entry['n']})"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def table_iii_markdown(metrics: Mapping) -> str:
    """The paper's Table III beside this run's agent, its camera check and its baselines on the same episodes
    (mean ± 95 % CI half-width)."""
    reward = metrics["reward"]
    label = REWARD_LABELS.get(reward, reward)
    policies = policy_sections(metrics)
    header = ["final error", "paper DQ", "paper Euler"] + [
        f"ours: {POLICY_LABELS[p]}" + (f" ({label})" if p == "agent" else "") for p in policies]
    rows = []
    for metric, name in reported_error_metrics(section["reach"] for section in policies.values()):
        paper = [_fmt(PAPER_TABLE_III[r][metric], 2) if metric in PAPER_TABLE_III[r] else "—" for r in ("dq", "euler")]
        rows.append([name, *paper] + [fmt_interval(section["reach"][metric]) for section in policies.values()])
    return _table(header, rows)


def reach_markdown(section: Mapping) -> str:
    """Errors and success rates of every policy (agent, camera check, baselines, oracle) in one eval.json section."""
    policies = policy_sections(section)
    rows = []
    for metric, name in reported_error_metrics(s["reach"] for s in policies.values()):
        rows.append([name] + [fmt_interval(s["reach"].get(metric)) for s in policies.values()])
    for key in sorted(k for k in section["reach"] if k.startswith("success_")):
        rows.append([key.replace("_", " ")] + [_fmt(s["reach"].get(key, math.nan), 2) for s in policies.values()])
    rows.append(["grasp success"] + [_fmt(s.get("grasp", {}).get("success_rate", math.nan), 2) for s in policies.values()])
    return _table(["metric"] + [POLICY_LABELS[p] for p in policies], rows)


def grasp_markdown(section: Mapping) -> str:
    """Grasp success per object and overall, agent and oracle, with episode counts."""
    oracle = section.get("oracle") or {}
    rows = []
    for object_id, part in sorted(section.get("per_object", {}).items()):
        o = oracle.get("per_object", {}).get(object_id, {})
        rows.append([f"`{object_id}`", str(part.get("episodes", "")), _fmt(part.get("grasp", {}).get("success_rate", math.nan), 2),
                     _fmt(o.get("grasp", {}).get("success_rate", math.nan), 2)])
    rows.append(["**overall**", str(episode_count(section) or ""), _fmt(section.get("grasp", {}).get("success_rate", math.nan), 2),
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
    for stage, summary in summaries.items():
        out += [f"- {stage} computed on: {compute_record.label(summary.get('compute'))}"]
    if hashes:
        for h in hashes:
            state = "" if h["matches"] is None else (" (matches the file)" if h["matches"] else " (**differs** from the file: re-run `dvc repro`)")
            out += [f"- dvc.lock, {h['role']} `{h['path']}`: md5 `{h['md5']}`{state}"]
    else:
        out += ["- dvc.lock: no entry for the inputs (run `dvc repro evaluate` to record their hashes)"]
    out += ["", "### Parameters", "", params_yaml_block(params, params_sections), ""]
    return "\n".join(out)
