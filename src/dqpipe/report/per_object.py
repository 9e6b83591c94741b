"""Runs side by side per object: one metric of each run's agent, beside the baselines of the first run.

Reads each run's ``metrics/eval_per_object.json`` (the evaluate stage's per-object figures on the fixed episode
list). The baselines (blind, do nothing, oracle) play the same episodes in every run of one code version, so
the first run's stand for all; a run whose objects differ shows "—" where it has none.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from dqpipe.errors import DqpipeError
from dqpipe.report.inputs import read_json
from dqpipe.report.markdown import _fmt, _table

# Metric name -> where it sits in a policy's per-object entry.
METRICS = {
    "angle_error_rad": ("reach", "angle_error_rad", "mean"),
    "linear_error_m": ("reach", "linear_error_m", "mean"),
    "grasp_success": ("grasp", "success_rate"),
}
BASELINES = ("blind", "do_nothing", "oracle")
SPLITS = ("train", "held_out")


def _value(entry: dict | None, metric: str) -> float | None:
    for key in METRICS[metric]:
        if not isinstance(entry, dict) or key not in entry:
            return None
        entry = entry[key]
    return float(entry)


def per_object_rows(run_dirs: Sequence[Path], metric: str = "angle_error_rad",
                    split: str = "train") -> tuple[list[str], list[list[float | None | str]]]:
    """Header and rows (object, each run's agent, then the first run's baselines) of ``metric`` per object."""
    if metric not in METRICS:
        raise DqpipeError(f"metric {metric!r} is not one of {', '.join(METRICS)}: pick one of those")
    if split not in SPLITS:
        raise DqpipeError(f"split {split!r} is not one of {', '.join(SPLITS)}: pick one of those")
    if not run_dirs:
        raise DqpipeError("no runs given: pass --runs DIR... (folders holding metrics/eval_per_object.json)")
    files = [read_json(Path(d) / "metrics" / "eval_per_object.json", "evaluate") for d in run_dirs]
    sections = []
    for run_dir, data in zip(run_dirs, files, strict=True):
        if split not in data:
            raise DqpipeError(f"{run_dir} has no {split} objects in metrics/eval_per_object.json: "
                              f"pick --split {' or '.join(s for s in SPLITS if s in data)}")
        sections.append(data[split])
    objects = list(dict.fromkeys(o for section in sections for o in section.get("agent", {})))
    baselines = [b for b in BASELINES if b in sections[0]]
    header = ["object", *(Path(d).name for d in run_dirs), *baselines]
    rows = []
    for obj in objects:
        row: list[float | None | str] = [obj]
        row += [_value(section.get("agent", {}).get(obj), metric) for section in sections]
        row += [_value(sections[0][b].get(obj), metric) for b in baselines]
        rows.append(row)
    return header, rows


def per_object_markdown(run_dirs: Sequence[Path], metric: str = "angle_error_rad", split: str = "train") -> str:
    """:func:`per_object_rows` as a markdown table, "—" where a run has no figure for an object."""
    header, rows = per_object_rows(run_dirs, metric, split)
    cells = [[row[0], *("—" if v is None else _fmt(v) for v in row[1:])] for row in rows]
    return f"{metric} per object, {split} objects (agent means; baselines of the first run):\n\n" + _table(header, cells)
