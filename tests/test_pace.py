"""dqpipe.learn.pace: a training stage's pace and ETA, never from a window that holds warm-up steps."""

from hypothesis import given
from hypothesis import strategies as st

from dqpipe.learn.pace import eta_min, pace_text, warmup_steps_in

LOG = (" since the last validation", "ETA after the next validation")  # as the training log words it


def test_eta_comes_from_the_last_interval_and_never_from_the_warm_up():
    # A paper-budget run logged "23.2 steps/s, ETA 28 min" at step 5 000 from its warm-up (no updates); it then
    # trained at 2.85 steps/s (~3.5 h left).
    assert pace_text(5000 / 215.5, 0, 5000, 43500, 5000, *LOG) == (
        "23.2 steps/s in the warm-up, without updates: ETA after the next validation")
    assert pace_text(2.85, 5000, 10000, 43500, 5000, *LOG) == "2.9 steps/s since the last validation, ETA 196 min"
    # Fine-tuning's first interval holds a 256-step warm-up in 5 000 steps: it was logged as "in the warm-up,
    # without updates", which was true of 5 % of them.
    assert pace_text(7.4, 0, 5000, 16500, 256, *LOG) == (
        "7.4 steps/s, the first 256 in the warm-up without updates: ETA after the next validation")
    assert pace_text(0.0, 5000, 10000, 43500, 5000, *LOG) == "0.0 steps/s since the last validation: ETA after the next validation"
    # SB3 ends a rollout a few steps past the total: the last validation's line said "ETA -0 min".
    assert pace_text(5.3, 102, 201, 200, 50, *LOG) == "5.3 steps/s since the last validation, ETA 0 min"


@given(start=st.integers(0, 100_000), length=st.integers(1, 100_000), learning_starts=st.integers(0, 100_000),
       steps_per_s=st.floats(0.01, 1000.0))
def test_no_eta_exactly_when_the_window_holds_warm_up_steps(start, length, learning_starts, steps_per_s):
    end = start + length
    warmup = warmup_steps_in(start, end, learning_starts)
    assert 0 <= warmup <= length
    assert (warmup > 0) == (start < learning_starts)
    minutes = eta_min(end, end + 6000, start, steps_per_s, learning_starts)
    assert (minutes is None) == (warmup > 0)
    if minutes is not None:
        assert abs(minutes - 6000 / steps_per_s / 60) <= 1e-9 * minutes
