"""Statistics over runs: smoothing, intervals over seeds, Wilson intervals of rates, Table III over seeds."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
from scipy import stats

from dqpipe.errors import DqpipeError
from dqpipe.stats import interval
from dqpipe.report.inputs import (
    FIXED_POLICIES, METRIC_RANGES, POLICY_LABELS, RunMetrics, TRAINING_STAGES, TrainingCurve, episode_count, policy_sections,
    reported_error_metrics,
)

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


def wilson_entry(rate: float, n: int, confidence: float = 0.95) -> dict:
    """A rate measured on ``n`` episodes as an interval entry (``mean``, ``ci95_low``/``ci95_high``: Wilson's, ``n``
    episodes, ``interval: wilson``), the shape of :func:`dqpipe.stats.interval`'s entries."""
    low, high = wilson_interval(rate, n, confidence)
    return {"mean": float(rate), "ci95_low": low, "ci95_high": high, "n": int(n), "interval": "wilson"}


def runs_interval(values: Sequence[float], over_episodes: Mapping | None, *, fixed_policy: bool = False) -> dict:
    """The mean over runs of one figure (a value per run) with its 95 % t-interval over runs; but where two or more
    runs measured exactly the same value, or the one run of a ``fixed_policy`` (one that does not learn:
    :data:`~dqpipe.report.inputs.FIXED_POLICIES`), ``over_episodes`` (one run's interval over its episodes: an
    eval.json entry, or :func:`wilson_entry` for a rate) marked ``over: episodes`` with the number of ``runs``.

    Why: the baselines and the oracle do not learn and every run evaluates them on the same episodes, so their
    figures are one measurement copied into each run; an interval over runs would be zero wide ("0.293 ± 0.000
    (n=3)"), a certainty that 50 episodes do not give (as an agent at 0.00 grasp success on every seed). With one
    run that measurement still has its episodes' interval; an agent's one run has no spread over seeds."""
    entry = seed_interval(values)
    alike = entry["n"] >= (1 if fixed_policy else 2) and np.ptp(np.asarray(values, dtype=float)) == 0
    if alike and over_episodes:
        return {**over_episodes, "over": "episodes", "runs": entry["n"]}
    return entry


def clipped_to_range(entry: Mapping, metric: str) -> dict:
    """``entry`` (a t-interval over runs) with ``ci95_low``/``ci95_high`` clipped to the values ``metric`` can take
    (:data:`~dqpipe.report.inputs.METRIC_RANGES`; ``grasp_success_rate`` is a ``success_rate``), marked
    ``clipped: true`` where a bound moved. Why: over two or three seeds the t-interval of a rate reached below 0
    ("0.05 ± 0.15"), which no success rate can be; the true mean lies in the range, so the clipped interval covers
    it at least as often. ``std`` and ``n`` stay, so the unclipped interval can be recomputed."""
    if entry.get("ci95_low") is None or entry.get("over") == "episodes":
        return dict(entry)
    floor, ceiling = METRIC_RANGES.get("success_rate" if metric == "grasp_success_rate" else metric, (-math.inf, math.inf))
    low, high = max(entry["ci95_low"], floor), min(entry["ci95_high"], ceiling)
    if (low, high) == (entry["ci95_low"], entry["ci95_high"]):
        return dict(entry)
    return {**entry, "ci95_low": low, "ci95_high": high, "clipped": True}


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



def aggregate_table_iii(runs: Sequence[RunMetrics], split: str = "train") -> dict:
    """Per reward and policy: each run's mean error, then the mean and t-interval over runs (seeds).

    ``split`` is ``train`` (eval.json's top level) or ``held_out``. Also aggregates the grasp success rate.
    Returns ``{reward: {"runs": n, policy: {metric: runs_interval}}}`` for each policy of
    :data:`~dqpipe.report.inputs.POLICY_LABELS` the runs hold (agent, camera check, baselines, oracle): a figure
    every run measured alike (the baselines, the oracle) gets its interval over one run's episodes; an interval over
    runs that reaches past its measure's range is clipped to it (:func:`clipped_to_range`).
    """
    table: dict = {}
    for reward in sorted({r.reward for r in runs}):
        chosen = [r for r in runs if r.reward == reward]
        sections = [policy_sections(_split(r.eval, split)) for r in chosen]
        sections = [s for s in sections if s]
        row = {"runs": len(sections), "seeds": sorted(r.seed for r in chosen if r.seed is not None)}
        for policy in POLICY_LABELS:
            found = [s[policy] for s in sections if policy in s]
            if not found:
                continue
            fixed = policy in FIXED_POLICIES
            row[policy] = {}
            for m, _ in reported_error_metrics(f["reach"] for f in found):
                # A run without the figure (NaN: no episodes in the split) is left out, as compare_rewards leaves it:
                # the cell and the verdict stand on the same runs, and one NaN does not blank the cell.
                measured = [f["reach"][m] for f in found if _finite(f["reach"][m].get("mean"))]
                if measured:
                    row[policy][m] = clipped_to_range(
                        runs_interval([e["mean"] for e in measured], measured[0], fixed_policy=fixed), m)
            grasped = [f for f in found if _finite((f.get("grasp") or {}).get("success_rate"))]
            if grasped:
                row[policy]["grasp_success_rate"] = clipped_to_range(runs_interval(
                    [f["grasp"]["success_rate"] for f in grasped],
                    wilson_entry(grasped[0]["grasp"]["success_rate"], episode_count(grasped[0])), fixed_policy=fixed),
                    "grasp_success_rate")
        if row["runs"]:
            table[reward] = row
    return table


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def _split(metrics: Mapping, split: str) -> Mapping | None:
    return metrics if split == "train" else metrics.get(split)


AGENT_MEASURES = (("linear_error_m", "linear error", "m", "lower"), ("angle_error_rad", "angle error", "rad", "lower"),
                  ("grasp_success_rate", "grasp success", "", "higher"))
"""The agent's measures a DQ-vs-Euler verdict weighs: key, name, unit, which direction is better."""


def agent_value(run: RunMetrics, measure: str, split: str = "train") -> float | None:
    """One run's agent figure of ``measure`` (:data:`AGENT_MEASURES`) on ``split``: the mean over its episodes."""
    section = _split(run.eval, split)
    if not section:
        return None
    if measure == "grasp_success_rate":
        return (section.get("grasp") or {}).get("success_rate")
    return ((section.get("reach") or {}).get(measure) or {}).get("mean")


SIGNIFICANCE_LEVEL = 0.05
"""The two-sided level at which a verdict calls a DQ-Euler difference significant (Welch's t-test over seeds)."""


def welch_p(a: Sequence[float], b: Sequence[float]) -> float:
    """Welch's two-sided p of two samples (at least two values each); NaN where neither varies, since the test's
    degrees of freedom are then 0/0 (scipy gave p = 0 for [0.02, 0.02, 0.02] against [0, 0, 0], which a verdict
    would have called significant on no spread at all)."""
    if np.ptp(np.asarray(a, dtype=float)) == 0 and np.ptp(np.asarray(b, dtype=float)) == 0:
        return math.nan
    with warnings.catch_warnings():
        # scipy warns of "precision loss" for a constant sample (e.g. grasp 0.02 on both seeds); its p is right.
        warnings.filterwarnings("ignore", "Precision loss", RuntimeWarning)
        return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def compare_rewards(runs: Sequence[RunMetrics], split: str = "train", better: str = "dq", other: str = "euler") -> dict:
    """``better`` against ``other`` on each of :data:`AGENT_MEASURES`, over the runs (seeds) of each reward.

    Per measure: both rewards' per-run values, their means, ``difference`` (``better``'s mean minus
    ``other``'s), ``wins`` (``better`` is better in the mean), ``beyond_seed_spread`` (the two rewards' ranges
    over seeds do not overlap: every seed of one beats every seed of the other; None with one run on a side, or
    where ``seeds_alike``: every seed of each reward measured the same value, so there is no spread) and Welch's
    two-sided ``p``
    (NaN with fewer than two runs a side). Empty when either reward has no runs.
    """
    out: dict = {}
    for measure, _, _, direction in AGENT_MEASURES:
        # A run without the figure, or with a NaN one (no episodes in the split), is left out: NaN compares False
        # with everything, so it read as "beyond the spread over seeds" and gave a verdict on no number.
        values = {reward: [v for r in runs if r.reward == reward
                           for v in [agent_value(r, measure, split)] if _finite(v)]
                  for reward in (better, other)}
        a, b = values[better], values[other]
        if not a or not b:
            continue
        difference = float(np.mean(a) - np.mean(b))
        wins = difference < 0 if direction == "lower" else difference > 0
        # With one run on a side there is no spread to be beyond; nor where every seed of both measured alike (one
        # episode in 50 apart on every seed is no decisive win): ``seeds_alike`` says which it is.
        alike = len(a) >= 2 and len(b) >= 2 and np.ptp(a) == 0 and np.ptp(b) == 0
        beyond = None if len(a) < 2 or len(b) < 2 or alike else not (max(a) >= min(b) and max(b) >= min(a))
        p = welch_p(a, b) if len(a) > 1 and len(b) > 1 else math.nan
        out[measure] = {better: a, other: b, f"{better}_mean": float(np.mean(a)), f"{other}_mean": float(np.mean(b)),
                        "difference": difference, "wins": bool(wins), "beyond_seed_spread": beyond,
                        "seeds_alike": bool(alike), "welch_p": p}
    return out
