"""Statistics of episode rows: means with t-intervals, rates, per-object summaries.

Shared by ``evaluate`` (which runs episodes) and ``report`` (which reads metrics files and never
imports the simulator). Rows are dicts with the keys ``dqpipe.evaluate.run_episode`` writes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import special


def success_key(threshold_m: float) -> str:
    """The row key of success at a distance threshold (metres): ``success_20mm`` for 0.02."""
    return f"success_{round(threshold_m * 1000)}mm"


def interval(values: Sequence[float], confidence: float = 0.95) -> dict:
    """Mean, sample standard deviation, the t-interval of the mean (``ci95_low``/``ci95_high``) and ``n``.

    Fewer than two values have no spread: ``std`` and the interval are None (null in JSON), not a zero-width
    interval that would claim a certainty one value cannot give."""
    values = np.asarray(values, dtype=np.float64)
    n = len(values)
    mean = float(values.mean()) if n else math.nan
    if n < 2:
        return {"mean": mean, "std": None, "ci95_low": None, "ci95_high": None, "n": n}
    std = float(values.std(ddof=1))
    # Student's t quantile, as scipy.stats.t.ppf computes it; importing scipy.stats would slow every stage's start
    # (benchmarks/RESULTS.md, "Stage start-up").
    half = float(special.stdtrit(n - 1, 0.5 + confidence / 2) * std / math.sqrt(n))
    return {"mean": mean, "std": std, "ci95_low": mean - half, "ci95_high": mean + half, "n": n}


def rate(flags: Sequence[bool]) -> float:
    return float(np.mean(np.asarray(flags, dtype=np.float64))) if len(flags) else math.nan


REACH_MEANS = ("linear_error_m", "angle_error_rad", "euler_error_rad", "return")
"""The episode-row keys :func:`summarize_reach` gives a mean with an interval."""
OPTIONAL_REACH_MEANS = ("angle_error_equivalent_rad",)
"""Those it gives one where the rows have the key (episode tables written before it was measured do not)."""


def summarize_reach(rows: Sequence[dict]) -> dict:
    """Means with intervals of the errors and the return; success rates."""
    keys = REACH_MEANS + tuple(k for k in OPTIONAL_REACH_MEANS if rows and all(k in r for r in rows))
    summary = {key: interval([r[key] for r in rows]) for key in keys}
    for key in sorted({k for r in rows for k in r if k.startswith("success_")}):
        summary[key] = rate([r[key] for r in rows])
    if rows and all("object_contacts" in r for r in rows):
        # Episodes whose reach touched the object: under reach_object: static it did not give way, as a real one would.
        summary["object_touched"] = rate([r["object_contacts"] > 0 for r in rows])
    return summary


def summarize(rows: Sequence[dict]) -> dict:
    """Reach and (where run) grasp summaries of a list of episodes."""
    out = {"reach": summarize_reach(rows)}
    if rows and "grasp_success" in rows[0]:
        out["grasp"] = {"success_rate": rate([r["grasp_success"] for r in rows])}
    return out


def summarize_per_object(rows: Sequence[dict]) -> dict:
    """:func:`summarize` for each object, with its episode count."""
    return {
        object_id: {"episodes": len(subset), **summarize(subset)}
        for object_id in sorted({r["object_id"] for r in rows})
        for subset in [[r for r in rows if r["object_id"] == object_id]]
    }
