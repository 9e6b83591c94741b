import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dqpipe.config import RewardParams
from dqpipe.errors import ConfigError
from dqpipe.rewards import PoseError, dq_error, error_function, euler_error, magnitude, reward, reward_function, weighted_error

PARAMS = RewardParams(eta=3.0, lambda_r=1 / np.pi, lambda_d=3.5, progress_scale=30.0, improvement_tolerance=1e-4,
                      contact_penalty=1.0, error_cost=0.0)
EXACT = RewardParams(eta=3.0, lambda_r=1 / np.pi, lambda_d=3.5, progress_scale=30.0, improvement_tolerance=0.0,
                     contact_penalty=1.0, error_cost=0.0)
DOWN = Rotation.from_euler("xyz", [np.pi, 0, 0]).as_quat()  # tool pointing down
TARGET = (np.array([0.1, -0.5, 0.1]), DOWN)


def test_step_towards_target_is_rewarded_and_away_is_punished():
    for name in ("dq", "euler"):
        measure = error_function(name)
        start = measure(np.array([0.3, -0.3, 0.4]), Rotation.from_euler("xyz", [2.8, 0.2, 0.3]).as_quat(), *TARGET)
        closer = measure(np.array([0.25, -0.35, 0.35]), Rotation.from_euler("xyz", [2.9, 0.15, 0.2]).as_quat(), *TARGET)
        farther = measure(np.array([0.35, -0.25, 0.45]), Rotation.from_euler("xyz", [2.7, 0.25, 0.4]).as_quat(), *TARGET)
        assert reward(closer, start, PARAMS) > 0, name
        assert reward(farther, start, PARAMS) < 0, name


def test_only_both_errors_shrinking_is_positive():
    previous = PoseError(1.0, 0.2)
    assert reward(PoseError(0.9, 0.1), previous, PARAMS) > 0
    assert reward(PoseError(1.1, 0.1), previous, PARAMS) < 0  # closer but more misoriented
    assert reward(PoseError(0.9, 0.3), previous, PARAMS) < 0
    assert reward(PoseError(1.0, 0.1), previous, PARAMS) < 0  # θ equal is not "shrank"
    assert reward(PoseError(1.0, 0.1), previous, PARAMS, rotation_controlled=False) > 0


@settings(max_examples=300, deadline=None)
@given(st.floats(0, np.pi), st.floats(0, 3), st.floats(0, np.pi), st.floats(0, 3))
def test_eq9_is_bounded_by_eta(theta, d, prev_theta, prev_d):
    r = reward(PoseError(theta, d), PoseError(prev_theta, prev_d), PARAMS)
    assert 0 < abs(r) <= PARAMS.eta
    assert np.isfinite(r)


def test_zero_error_is_guarded():
    assert magnitude(PoseError(0.0, 0.0), PARAMS) == PARAMS.eta
    position, quat = TARGET
    error = dq_error(position, quat, position, quat)
    assert error == PoseError(0.0, 0.0)


def test_dq_and_euler_differ_as_the_paper_describes():
    """Same poses, two measures: dq's d is half the metric distance, and its θ is the geodesic angle,
    while the Euler norm is inflated across the ±π seam (a 0.02 rad rotation reads as ~2π)."""
    position = np.array([0.2, -0.5, 0.1])
    near_seam_a = Rotation.from_euler("xyz", [np.pi - 0.01, 0, 0]).as_quat()
    near_seam_b = Rotation.from_euler("xyz", [-np.pi + 0.01, 0, 0]).as_quat()
    dq_e = dq_error(position, near_seam_a, position + [0.1, 0, 0], near_seam_b)
    eu_e = euler_error(position, near_seam_a, position + [0.1, 0, 0], near_seam_b)
    assert dq_e.theta == pytest.approx(0.02, abs=1e-9)
    assert eu_e.theta > 6.0
    assert dq_e.d == pytest.approx(0.05, abs=1e-12)
    assert eu_e.d == pytest.approx(0.1, abs=1e-12)
    assert magnitude(dq_e, PARAMS) > magnitude(eu_e, PARAMS)


def test_unknown_reward_lists_valid_names():
    with pytest.raises(ConfigError, match="unknown reward 'typo': use one of dq, euler"):
        error_function("typo")


def test_unknown_form_lists_valid_names():
    with pytest.raises(ConfigError, match="unknown reward_form 'typo': use one of eq9, progress"):
        reward_function("typo")


def test_eq9_with_zero_tolerance_is_the_paper_to_the_letter():
    previous = PoseError(1.0, 0.2)
    tiny = PoseError(1.0 - 1e-9, 0.2 - 1e-9)
    assert reward(tiny, previous, EXACT) > 0
    assert reward(PoseError(1.0, 0.2), previous, EXACT) < 0


@settings(max_examples=200, deadline=None)
@given(st.floats(0.01, np.pi), st.floats(0.001, 1.0), st.floats(-5e-5, 5e-5), st.floats(-5e-5, 5e-5))
def test_eq9_jitter_below_the_tolerance_is_never_rewarded(theta, d, jitter_theta, jitter_d):
    """A step that does not move the tool (IK refused, arm blocked) only jitters θ and d: always −, not a coin flip."""
    previous = PoseError(theta, d)
    jittered = PoseError(theta + jitter_theta, d + jitter_d)
    assert reward(jittered, previous, PARAMS) == -magnitude(jittered, PARAMS)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0, np.pi), st.floats(0, 2.0)), min_size=2, max_size=40))
def test_progress_return_telescopes_to_the_error_reduction(errors):
    """The undiscounted return of the progress form is k·(E(0) − E(T)): whatever the path, only the final
    error counts, so wandering, stalling or ending early never pays more than finishing the approach."""
    errors = [PoseError(*e) for e in errors]
    total = sum(reward(b, a, PARAMS, form="progress") for a, b in zip(errors, errors[1:]))
    expected = PARAMS.progress_scale * (weighted_error(errors[0], PARAMS) - weighted_error(errors[-1], PARAMS))
    assert total == pytest.approx(expected, abs=1e-9)


def test_progress_pays_nothing_for_standing_still_and_is_signed_by_the_step():
    here = PoseError(0.5, 0.1)
    assert reward(here, here, PARAMS, form="progress") == 0.0
    assert reward(PoseError(0.4, 0.05), here, PARAMS, form="progress") > 0
    assert reward(PoseError(0.6, 0.15), here, PARAMS, form="progress") < 0


def test_a_table_contact_costs_in_the_progress_form_only():
    here, closer = PoseError(0.5, 0.1), PoseError(0.4, 0.05)
    free = reward(closer, here, PARAMS, form="progress")
    assert reward(closer, here, PARAMS, form="progress", table_contact=True) == pytest.approx(free - PARAMS.contact_penalty)
    assert reward(closer, here, PARAMS, table_contact=True) == reward(closer, here, PARAMS)  # Eq. 9 as printed


def test_error_cost_charges_the_remaining_error_every_step():
    """With ``error_cost`` w the progress form also costs w·E(t): standing still far away is no longer free,
    and being at the target is worth more than hovering near it (the weak (1 − γ)·k·E preference)."""
    import dataclasses

    costly = dataclasses.replace(PARAMS, error_cost=2.0)
    far, near, at = PoseError(0.5, 0.1), PoseError(0.05, 0.01), PoseError(0.0, 0.0)
    assert reward(far, far, costly, form="progress") == pytest.approx(-2.0 * weighted_error(far, PARAMS))
    assert reward(at, at, costly, form="progress") == 0.0
    assert reward(near, near, costly, form="progress") < 0.0
    step = reward(near, far, costly, form="progress")
    assert step == pytest.approx(reward(near, far, PARAMS, form="progress") - 2.0 * weighted_error(near, PARAMS))
    assert reward(near, far, costly) == reward(near, far, PARAMS)  # Eq. 9 has no such term


def test_eq9_punishes_standing_still_near_the_target_hardest():
    """Why Eq. 9 alone does not learn: a non-improving step costs most next to the target."""
    near, far = PoseError(0.05, 0.005), PoseError(2.0, 0.5)
    assert reward(near, near, PARAMS) < reward(far, far, PARAMS) < 0
