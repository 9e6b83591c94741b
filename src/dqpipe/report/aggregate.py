"""Several runs: the aggregate report (per configuration: a verdict, Table III and Fig. 4 over seeds, Fig. 3 with
a band) and the one-row-per-run table."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from dqpipe import compute_record
from dqpipe.config import REWARD_LABELS, REWARDS
from dqpipe.errors import AssetError, DqpipeError
from dqpipe.io import atomic_dir, write_json_atomic, write_text_atomic
from dqpipe.report.configurations import group_runs
from dqpipe.report.figures import (
    FIGURES,
    plot_grasp_per_object_over_seeds,
    plot_table_iii,
    plot_training_reward,
)
from dqpipe.report.inputs import (
    POLICY_LABELS,
    TRAINING_STAGES,
    TRAINING_SUMMARIES,
    RunMetrics,
    missing_file,
    read_run_files,
    read_validation,
    reported_error_metrics,
    run_compute,
    run_wall_time_s,
)
from dqpipe.report.markdown import _fmt, _table, fmt_interval
from dqpipe.report.targets import Target, check_targets, targets_markdown
from dqpipe.report.paper import PAPER_GRASP_SOURCE, PAPER_GRASP_SUCCESS, PAPER_TABLE_III
from dqpipe.report.statistics import (
    AGENT_MEASURES,
    SIGNIFICANCE_LEVEL,
    aggregate_table_iii,
    compare_rewards,
)


def _table_iii_rows(tab: Mapping, with_paper: bool) -> tuple[list[str], list[list[str]]]:
    """Header and rows of Table III (errors and grasp success per reward) for one configuration's table."""
    policies = [p for p in POLICY_LABELS if any(p in tab.get(r, {}) for r in tab)]
    rewards = [r for r in REWARDS if r in tab]
    rows = []
    # An optional error only where every run of both rewards measured it: their rows then stand on the same seeds.
    for metric, name in reported_error_metrics(tab[reward].get("agent", {}) for reward in rewards):
        for reward in rewards:
            paper = _fmt(PAPER_TABLE_III[reward][metric], 2) if metric in PAPER_TABLE_III.get(reward, {}) else "—"
            rows.append([name, REWARD_LABELS[reward], paper if with_paper else ""]
                        + [fmt_interval(tab[reward].get(p, {}).get(metric)) for p in policies])
    for reward in rewards:
        paper = PAPER_GRASP_SUCCESS.get(reward)
        paper_text = f"≈ {paper[0]:.2f} ± {paper[1]:.2f} †" if paper else "—"
        rows.append(["grasp success", REWARD_LABELS[reward], paper_text if with_paper else ""]
                    + [fmt_interval(tab[reward].get(p, {}).get("grasp_success_rate"), 2) for p in policies])
    return ["metric", "reward", "paper"] + [f"ours: {POLICY_LABELS[p]}" for p in policies], rows


def p_text(p: float) -> str:
    """Welch's p with two significant figures, or as many more as it takes not to round it onto or across the
    verdict's level (0.0496 is "0.0496" and 0.04996 "0.04996", not "0.05" in a sentence that calls it significant)."""
    for digits in range(2, 10):
        text = f"{p:.{digits}g}"
        if float(text) != SIGNIFICANCE_LEVEL and (float(text) < SIGNIFICANCE_LEVEL) == (p < SIGNIFICANCE_LEVEL):
            break
    return text


def verdict_markdown(label: str, comparison: Mapping, other: str = "euler") -> str:
    """One paragraph, written from the numbers: does DQ beat ``other`` (a baseline reward) in this configuration,
    by how much, and is the difference beyond the seed-to-seed spread?"""
    name_other = REWARD_LABELS[other]
    if not comparison:
        return f"**{label}:** no verdict: it needs runs of both rewards."
    # A run without a measure's figure is left out of that measure alone: the counts can differ between measures.
    counts = {measure: (len(c["dq"]), len(c[other])) for measure, c in comparison.items()}
    n_dq, n_euler = (max(n[side] for n in counts.values()) for side in (0, 1))

    def single(na: int, nb: int) -> str:  # no spread over seeds where a side has one run: which side(s), in words
        return "one run on a side" if na < 2 and nb < 2 else f"one {'DQ' if na < 2 else name_other} run"

    parts, beyond, behind = [], [], []
    for measure, name, unit, _ in AGENT_MEASURES:
        c = comparison.get(measure)
        if c is None:
            continue
        na, nb = counts[measure]
        digits = 2 if measure == "grasp_success_rate" else 3
        unit_text = f" {unit}" if unit else ""
        spread = ("every seed alike on both sides: no spread over seeds" if c.get("seeds_alike")
                  else {True: "beyond the spread over seeds", False: "within the spread over seeds",
                        None: single(na, nb)}[c["beyond_seed_spread"]])
        runs_text = f", n = {na} and {nb}" if (na, nb) != (n_dq, n_euler) else ""
        p = f", Welch p = {p_text(c['welch_p'])}" if math.isfinite(c["welch_p"]) else ""
        parts.append(f"{name} {c['dq_mean']:.{digits}f} against {c[f'{other}_mean']:.{digits}f}{unit_text} "
                     f"({'DQ better' if c['wins'] else f'{name_other} better' if c['difference'] else 'equal'} by "
                     f"{abs(c['difference']):.{digits}f}{unit_text}, {spread}{runs_text}{p})")
        if c["beyond_seed_spread"]:
            (beyond if c["wins"] else behind).append(name)
    wins = [name for measure, name, _, _ in AGENT_MEASURES if comparison.get(measure, {}).get("wins")]
    if beyond or behind:
        summary = "; ".join(([f"DQ beats {name_other} beyond the spread over seeds on {', '.join(beyond)}"] if beyond else [])
                            + ([f"{name_other} beats DQ beyond it on {', '.join(behind)}"] if behind else []))
        summary += " (every seed of one better than every seed of the other)"
    elif wins:
        summary = f"DQ is better in the mean on {', '.join(wins)}, but no difference is beyond the spread over seeds"
    else:
        summary = f"DQ does not beat {name_other} on any measure"
    # Apart ranges are weak evidence with few seeds (two a side: by luck alone, one chance in six that both DQ
    # seeds beat both Euler seeds), so the paragraph also says which differences Welch's test finds significant.
    significant = [f"{name} ({'DQ' if comparison[measure]['wins'] else name_other} better)"
                   for measure, name, _, _ in AGENT_MEASURES
                   if comparison.get(measure, {}).get("welch_p", math.nan) < SIGNIFICANCE_LEVEL]
    level = f"{SIGNIFICANCE_LEVEL:.0%}".replace("%", " %")
    summary += (f"; significant at the {level} level (Welch) on {', '.join(significant)}" if significant
                else f"; no difference is significant at the {level} level (Welch, n = {n_dq} and {n_euler})")
    if n_dq < 2 or n_euler < 2:
        summary = (f"DQ is better in the mean on {', '.join(wins)}" if wins else "DQ is not better on any measure") + (
            f", with {single(n_dq, n_euler)}: no spread over seeds to judge it against")
    return f"**{label}** ({n_dq} DQ and {n_euler} {name_other} runs, means over runs, DQ first): " + "; ".join(parts) + f". {summary}."


def against_baseline_markdown(label: str, table: Mapping, baseline: str = "blind") -> str:
    """One paragraph, written from the numbers: each reward's agent against ``baseline`` (a policy that does not
    learn, evaluated by the same runs on the same episodes; blind by default: one fixed pose, the bar a policy that
    ignores its cameras reaches), per measure of :data:`AGENT_MEASURES`; and whether the baseline's figure lies
    within the agent's 95 % interval over seeds. ``table``: :func:`aggregate_table_iii`'s. Empty without both."""
    name_baseline = POLICY_LABELS[baseline]
    parts, not_better = [], []
    for reward in [r for r in REWARDS if r in table]:
        agent, fixed = table[reward].get("agent"), table[reward].get(baseline)
        if not agent or not fixed:
            continue
        items, lost = [], []
        for measure, name, unit, direction in AGENT_MEASURES:
            a, b = agent.get(measure), fixed.get(measure)
            if not a or not b or not (math.isfinite(a["mean"]) and math.isfinite(b["mean"])):
                continue
            digits = 2 if measure == "grasp_success_rate" else 3
            difference = a["mean"] - b["mean"]
            better = difference < 0 if direction == "lower" else difference > 0
            if not better:
                lost.append(name)
            if a["n"] < 2:
                spread = "one run"
            else:
                inside = a["ci95_low"] <= b["mean"] <= a["ci95_high"]
                # Every seed alike (e.g. no grasp in any run): the agent's interval is over one run's episodes.
                over = "its episodes (every run alike)" if a.get("over") == "episodes" else "seeds"
                spread = f"{'within' if inside else 'outside'} {REWARD_LABELS[reward]}'s 95 % interval over {over}"
            who = REWARD_LABELS[reward] if better else (name_baseline.split(" (")[0] if difference else "neither")
            items.append(f"{name} {_fmt(a['mean'], digits)} against {_fmt(b['mean'], digits)}{f' {unit}' if unit else ''} "
                         f"({who} better; {spread})")
        if items:
            parts.append(f"{REWARD_LABELS[reward]}: " + ", ".join(items))
            if lost:
                not_better.append(f"{REWARD_LABELS[reward]} on {', '.join(lost)}")
    if not parts:
        return ""
    summary = ("Not better than it in the mean: " + "; ".join(not_better) if not_better
               else "Every agent is better than it in the mean on every measure")
    return (f"**{label}, against the {name_baseline} baseline** (the same episodes; means over runs): "
            + "; ".join(parts) + f". {summary}.")


def videos_markdown(videos: Sequence[str]) -> list[str]:
    """The section linking the evaluation videos (``python -m dqpipe.video``), paths relative to the report."""
    if not videos:
        return []
    out = ["## Evaluation videos", "",
           ("Fixed evaluation episodes, rendered by `python -m dqpipe.video`: per agent one row, the front and the "
            "wrist camera in colour (never seen by the policy), the TCP-to-target error on every frame."), ""]
    for video in videos:
        out += [f"- [{video}]({video})", "", f"  ![{video}]({video})", ""]
    return out


def aggregate_markdown(groups: Sequence[Mapping], runs: Sequence[RunMetrics], figures_subdir: str,
                       videos: Sequence[str] = (), targets: Sequence[Mapping] = ()) -> str:
    """``report.md`` of several runs: per configuration, the verdict, Table III and Fig. 4 over seeds, held-out
    objects apart; the targets (:func:`dqpipe.report.targets.check_targets`); the evaluation videos; then the runs
    and the code revisions they came from."""
    out = ["# dqpipe aggregate report: DQ vs Euler over seeds", "",
           ("Each run's mean over its evaluation episodes, then the mean over runs with a 95 % t-interval over runs "
            "(± half-width, n = runs; written [low, high] where it reached past the values a measure can take, as a rate "
            "below 0, and was clipped to them). A figure that every run measured alike (the baselines and the oracle, which do not "
            "learn, on the same episodes) has no spread over runs: its interval is over one run's episodes instead (t, or "
            "Wilson in brackets for a rate), as its cell says. Runs are averaged only within one configuration (all params but the reward "
            "and the seed, one code revision, one precision where recorded). Generated by `python -m dqpipe.report aggregate`; do not edit by hand."), "",
           "## Verdict", ""]
    out += [verdict_markdown(g["label"], g["comparison"]) + "\n" for g in groups]
    # The held-out objects were never trained on: their comparison is a verdict of its own, never pooled with the above.
    # (Where only some of a group's runs evaluated held-out objects, the verdict says it has none, not nothing.)
    out += [verdict_markdown(f'{g["label"]}, held-out objects', g["comparison_held_out"]) + "\n"
            for g in groups if g["held_out"]]
    # An agent's number means little alone: the verdict also sets each agent against one fixed pose, on both splits.
    out += [paragraph + "\n" for g in groups for label, tab in ((g["label"], g["train"]),
                                                                 (f'{g["label"]}, held-out objects', g["held_out"]))
            if (paragraph := against_baseline_markdown(label, tab))]
    # A baseline beyond the paper's (reward: euler_wrapped) gets a verdict of its own where a group has its runs.
    out += [verdict_markdown(f'{g["label"]}, against {REWARD_LABELS[other]}', compare_rewards(g["runs"], "train", other=other),
                             other) + "\n"
            for g in groups for other in REWARDS if other not in ("dq", "euler") and any(r.reward == other for r in g["runs"])]
    out += targets_markdown(targets)
    for g in groups:
        out += [f"## Configuration: {g['label']}", ""]
        if g["differences"]:
            out += ["What sets it apart from the other configurations here: "
                    + ", ".join(f"`{k}` = `{v}`" for k, v in g["differences"].items()) + ".", ""]
        for title, tab, with_paper in (("Table III: final error, trained objects", g["train"], True),
                                       ("Held-out objects (never trained on)", g["held_out"], False)):
            if not tab:
                continue
            header, rows = _table_iii_rows(tab, with_paper)
            out += [f"### {title}", "", _table(header, rows), ""]
        out += [f"![Table III, {g['label']}]({figures_subdir}/{g['figures']['table_iii']})", "",
                f"![Fig. 4, {g['label']}]({figures_subdir}/{g['figures']['grasp_success']})", ""]
        if "training_reward" in g["figures"]:
            out += [f"![Reward during training, {g['label']}]({figures_subdir}/{g['figures']['training_reward']})", ""]
    out += ["Paper errors: Frau-Alfaro et al., Table III (their reward form, Eq. 9). † " + PAPER_GRASP_SOURCE + ".", ""]
    out += videos_markdown(videos)
    revisions = sorted({r.revision for r in runs if r.revision})
    unknown = sum(1 for r in runs if not r.revision)
    out += ["## Runs", "", _table(["run", "configuration", "reward", "seed", "episodes", "code revision", "computed on"],
                                  [[r.name, g["label"], r.reward, str(r.seed), str(r.eval.get("episodes")),
                                    (r.revision or "unknown")[:10], compute_record.label(r.compute)]
                                   for g in groups for r in g["runs"]]), ""]
    if any(r.compute is None for r in runs):
        out += ["\"not recorded\": the run's code predates the record of its machine and precision "
                "(`sac.precision: auto` trains in bf16 where the CPU has native bf16, else in fp32).", ""]
    if len(revisions) == 1 and not unknown:
        out += [f"All runs come from commit `{revisions[0]}`.", ""]
    elif not revisions:
        out += ["The runs' code revision is unknown (no `git-revision` beside their `metrics/`).", ""]
    else:
        out += [f"The runs come from {len(revisions)} commits" + (f" ({unknown} of unknown revision)" if unknown else "")
                + ": compare them knowing their code differs.", ""]
    return "\n".join(out)


def _json_numbers(value):
    """``value`` with NaN and ±inf as None (null): JSON has no such numbers, and Python's bare ``NaN`` (Welch's p
    with one run on a side) is refused by strict parsers."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: _json_numbers(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_numbers(v) for v in value]
    return value


def build_aggregate(runs: Sequence[RunMetrics], out_dir: Path, *, smoothing_window: int = 20, band: str = "minmax",
                    figures_subdir: str = "figures", videos_dir: Path | None = None,
                    targets: Sequence[Target] = ()) -> Path:
    """Write the multi-seed report to ``out_dir``: ``report.md``, ``aggregate.json`` and ``figures/``, each
    replaced whole (whatever else ``out_dir`` holds, such as the runs or the videos, is left alone): one Table
    III, Fig. 4 and verdict per configuration (:func:`~dqpipe.report.configurations.group_runs`), each of
    ``targets`` checked against it; the GIFs under ``videos_dir`` are linked from the report."""
    if not runs:
        raise DqpipeError("no evaluated runs to aggregate: pass --runs DIR... or --experiments exp.json with metrics/eval.json")
    out_dir = Path(out_dir)
    videos = []
    if videos_dir is not None:
        if not Path(videos_dir).is_dir():
            raise DqpipeError(f"videos folder {videos_dir} not found: render them with `python -m dqpipe.video --out {videos_dir}` "
                              "or leave out --videos")
        videos = [os.path.relpath(v, out_dir) for v in sorted(Path(videos_dir).rglob("*.gif"))]
    groups = []
    configurations = group_runs(runs)
    checked = check_targets(targets, configurations)  # reads episode files: fails, if it does, before any output
    with atomic_dir(out_dir / figures_subdir) as figures:
        for number, group in enumerate(configurations, start=1):
            # Numbered file names: a label can be long (every param that sets a group apart).
            names = {k: f"{Path(v).stem}_{number}_{group.reward_form}.png" for k, v in FIGURES.items()}
            table = aggregate_table_iii(group.runs, "train")
            plot_table_iii(table, figures / names["table_iii"])
            by_reward: dict[str, list[RunMetrics]] = {}
            for r in group.runs:
                by_reward.setdefault(r.reward, []).append(r)
            plot_grasp_per_object_over_seeds(by_reward, figures / names["grasp_success"], title=group.label)
            drawn = {"table_iii": names["table_iii"], "grasp_success": names["grasp_success"]}
            curves = {reward: [r.curve for r in members if r.curve is not None] for reward, members in by_reward.items()}
            if any(curves.values()):
                plot_training_reward({k: v for k, v in curves.items() if v}, figures / names["training_reward"],
                                     window=smoothing_window, band=band)
                drawn["training_reward"] = names["training_reward"]
            groups.append({"label": group.label, "reward_form": group.reward_form,
                           "differences": dict(group.differences),
                           "runs": group.runs, "train": table, "held_out": aggregate_table_iii(group.runs, "held_out"),
                           "comparison": compare_rewards(group.runs, "train"),
                           "comparison_held_out": compare_rewards(group.runs, "held_out"), "figures": drawn})
    write_json_atomic(out_dir / "aggregate.json", _json_numbers({
        "configurations": [{**{k: v for k, v in g.items() if k != "runs"},
                            "runs": [{"name": r.name, "reward": r.reward, "seed": r.seed, "revision": r.revision}
                                     for r in g["runs"]]} for g in groups],
        "targets": checked, "videos": videos}))
    write_text_atomic(out_dir / "report.md", aggregate_markdown(groups, runs, figures_subdir, videos, checked))
    return out_dir / "report.md"


RUN_TABLE_COLUMNS = (
    "run", "reward", "reward_form", "encoder", "aux_frame", "aux_snapshots", "encoder_pool", "warmup_yaw_offset_rad",
    "seed", "steps",
    "pretrain_object", "finetune_keeps_buffer", "gamma", "error_cost",
    "linear_error_m", "angle_error_rad", "success_20mm", "grasp_success",
    "blind_linear_error_m", "blind_angle_error_rad", "do_nothing_linear_error_m", "oracle_linear_error_m",
    "shuffled_images_linear_error_m", "shuffled_images_angle_error_rad", "pretrain_best_validation_linear_error_m",
    "pretrain_final_validation_linear_error_m", "wall_time_s", "precision", "processor",
)
"""``table.csv``'s columns. Errors are means over the evaluation episodes (m, rad); ``blind_*``, ``do_nothing_*``,
``oracle_*`` and ``shuffled_images_*`` are those policies on the same episodes; ``pretrain_best_validation_*`` is
the validation error of pre-training's best checkpoint (the one fine-tuning starts from: highest pose success,
then lowest linear error), ``pretrain_final_validation_*`` that of its last round; ``wall_time_s`` is training
(every session's) plus evaluation."""


def _pretrain_objects(objects: Mapping) -> str:
    """``objects.pretrain`` of a run's params.yaml in one cell: the id, ``+``-joined ids, or ``all train``."""
    pretrain = objects["pretrain"]
    ids = [pretrain] if isinstance(pretrain, str) else list(pretrain)
    if len(ids) > 1 and sorted(ids) == sorted(objects.get("train", [])):
        return "all train"
    return "+".join(ids)


def run_table_row(run_dir: Path) -> dict:
    """One row of a results table from a run folder (``metrics/`` and ``params.yaml`` of a real run)."""
    run_dir = Path(run_dir)
    files = read_run_files(run_dir)
    metrics, raw = files.eval, files.params
    if not raw:
        raise AssetError(f"{run_dir}/params.yaml not found: copy the run's params.yaml beside its metrics/")
    for stage, path, summary in zip(TRAINING_STAGES, TRAINING_SUMMARIES, files.summaries):
        if summary is None:
            raise missing_file(run_dir / path, stage)
    summaries = files.summaries
    mean = lambda section, key: section["reach"][key]["mean"]
    validation = read_validation(run_dir / "metrics", "pretrain")
    baselines, ablation = metrics.get("baselines", {}), metrics.get("ablation", {})
    shuffled = ablation.get("shuffled_images")
    sac = raw.get("sac") or {}
    encoder = sac.get("encoder", "critic")
    return {
        "run": run_dir.name, "reward": raw["reward"], "reward_form": raw.get("reward_form", "eq9"),
        "encoder": encoder, "seed": raw.get("seed"),
        "aux_frame": sac.get("aux_frame", "base") if encoder in ("aux", "aux_only") else "",
        "aux_snapshots": int(sac.get("aux_snapshots", 0)) if encoder in ("aux", "aux_only") else "",
        "encoder_pool": sac.get("encoder_pool", "flatten"),
        "warmup_yaw_offset_rad": float(sac.get("warmup_yaw_offset_rad", 0.0)) if sac.get("warmup") == "oracle" else "",
        "steps": sum(int(s["steps"]) for s in summaries),
        # The knobs the learning configurations differ in (defaults: before the param existed).
        "pretrain_object": _pretrain_objects(raw["objects"]),
        "finetune_keeps_buffer": bool(raw["finetune"].get("keep_replay_buffer", False)),
        "gamma": float(raw["sac"]["gamma"]), "error_cost": float((raw.get("reward_params") or {}).get("error_cost", 0.0)),
        "linear_error_m": mean(metrics, "linear_error_m"), "angle_error_rad": mean(metrics, "angle_error_rad"),
        "success_20mm": metrics["reach"]["success_20mm"], "grasp_success": metrics["grasp"]["success_rate"],
        "blind_linear_error_m": mean(baselines["blind"], "linear_error_m") if "blind" in baselines else "",
        "blind_angle_error_rad": mean(baselines["blind"], "angle_error_rad") if "blind" in baselines else "",
        "do_nothing_linear_error_m": mean(baselines["do_nothing"], "linear_error_m") if "do_nothing" in baselines else "",
        "oracle_linear_error_m": mean(metrics["oracle"], "linear_error_m"),
        "shuffled_images_linear_error_m": mean(shuffled, "linear_error_m") if shuffled else "",
        "shuffled_images_angle_error_rad": mean(shuffled, "angle_error_rad") if shuffled else "",
        # The checkpoint fine-tuning starts from (highest pose success, then lowest linear error), not the lowest
        # error of any round.
        "pretrain_best_validation_linear_error_m": float((summaries[0].get("best") or {}).get("linear_error_m", math.nan)),
        "pretrain_final_validation_linear_error_m": float(validation["linear_error_m"][-1]),
        # What the wall time was measured on, and what the encoder computed in ("" where not recorded).
        **_compute_columns(summaries),
        "wall_time_s": round(run_wall_time_s(summaries, metrics, partial=True), 1),
    }


def _compute_columns(summaries: Sequence[Mapping]) -> dict:
    compute = run_compute(summaries) or {}
    # Cells of a comma-separated file: a processor's name could hold a comma.
    return {"precision": str(compute.get("precision", "")), "processor": str(compute.get("processor", "")).replace(",", " ")}


def _cell(column: str, value) -> str:
    """A table.csv cell: floats to 4 decimals, the wall time (seconds) to 1."""
    if isinstance(value, float):
        return f"{value:.1f}" if column == "wall_time_s" else f"{value:.4f}"
    return str(value)


def write_run_table(run_dirs: Sequence[Path], out_csv: Path) -> list[dict]:
    """``table.csv``: one row per run folder, in the order given (columns: :data:`RUN_TABLE_COLUMNS`)."""
    rows = [run_table_row(d) for d in run_dirs]
    if not rows:
        raise DqpipeError("no runs: pass --runs DIR... (each with metrics/ and params.yaml)")
    lines = [",".join(RUN_TABLE_COLUMNS)]
    for row in rows:
        lines.append(",".join(_cell(c, row[c]) for c in RUN_TABLE_COLUMNS))
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_csv, "\n".join(lines) + "\n")
    return rows
