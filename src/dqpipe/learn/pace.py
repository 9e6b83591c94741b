"""A training stage's pace and the ETA of its remaining env steps, for the training log (``dqpipe.learn.train``) and
the grid's progress lines (``dqpipe.progress``).

The warm-up's steps (those up to SB3's ``learning_starts``) make no gradient updates and run several times faster
than the rest, so a pace measured over a window that holds any of them gives no ETA. Light on imports: the
progress command reads files only.
"""

from __future__ import annotations


def warmup_steps_in(window_start: int, window_end: int, learning_starts: int) -> int:
    """How many of the env steps after ``window_start`` up to ``window_end`` are warm-up steps (≤ ``learning_starts``)."""
    return max(0, min(learning_starts, window_end) - window_start)


def eta_min(step: int, total_steps: int, window_start: int, steps_per_s: float, learning_starts: int) -> float | None:
    """Minutes left for ``total_steps - step`` env steps at ``steps_per_s`` (measured over the steps after
    ``window_start`` up to ``step``); None if that window holds warm-up steps or no pace."""
    if warmup_steps_in(window_start, step, learning_starts) > 0 or steps_per_s <= 0:
        return None
    return max(0, total_steps - step) / steps_per_s / 60  # SB3 may end a rollout a few steps past the total


def pace_text(steps_per_s: float, window_start: int, step: int, total_steps: int, learning_starts: int,
              window: str, no_eta: str) -> str:
    """E.g. "2.9 steps/s since the last validation, ETA 196 min", or, for a window that holds warm-up steps, how many
    of them it holds and then ``no_eta`` (when an ETA will come). ``window`` names the window ("" for none)."""
    warmup = warmup_steps_in(window_start, step, learning_starts)
    if warmup >= step - window_start:
        return f"{steps_per_s:.1f} steps/s in the warm-up, without updates: {no_eta}"
    if warmup > 0:  # e.g. fine-tuning's 256-step warm-up at the start of its first 5 000-step interval
        return f"{steps_per_s:.1f} steps/s, the first {warmup} in the warm-up without updates: {no_eta}"
    minutes = eta_min(step, total_steps, window_start, steps_per_s, learning_starts)
    return f"{steps_per_s:.1f} steps/s{window}, ETA {minutes:.0f} min" if minutes is not None else (
        f"{steps_per_s:.1f} steps/s{window}: {no_eta}")
