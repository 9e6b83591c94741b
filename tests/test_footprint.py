"""Footprint features (principal yaw, rotational symmetry) of synthetic shapes."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dqpipe.assets.resting import footprint


def _box_points(length_m: float, width_m: float, yaw_rad: float, n: int = 4000) -> np.ndarray:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.5, 0.5, (n, 2)) * [length_m, width_m]
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    xy = xy @ np.array([[c, s], [-s, c]])
    return np.column_stack([xy, rng.uniform(0.0, 0.05, n)])


def _angle_mod(angle: float, period: float) -> float:
    """Distance of ``angle`` from the nearest multiple of ``period``."""
    r = math.remainder(angle, period)
    return abs(r)


@settings(max_examples=15, deadline=None)
@given(st.floats(-math.pi, math.pi))
def test_a_square_has_four_fold_symmetry_and_its_yaw_is_a_side(yaw):
    feet = footprint(_box_points(0.066, 0.066, yaw))
    assert feet.symmetry == 4
    # Before four-fold symmetry the cube had two-fold symmetry: of two yaws a quarter turn apart, which look
    # the same, the target asked for one (the agent could only guess). The isotropic covariance's axis is
    # arbitrary, so the yaw comes from the sides.
    assert _angle_mod(feet.principal_yaw_rad - yaw, math.pi / 2) < math.radians(2)
    assert -math.pi / 4 <= feet.principal_yaw_rad <= math.pi / 4


@settings(max_examples=15, deadline=None)
@given(st.floats(-math.pi, math.pi))
def test_a_rectangle_has_two_fold_symmetry_along_its_long_side(yaw):
    feet = footprint(_box_points(0.079, 0.054, yaw))  # the foam brick's footprint
    assert feet.symmetry == 2
    assert _angle_mod(feet.principal_yaw_rad - yaw, math.pi) < math.radians(2)
    assert feet.extent_major_m > feet.extent_minor_m


def test_a_disc_is_continuous_and_an_l_shape_has_no_symmetry():
    rng = np.random.default_rng(1)
    r, a = 0.05 * np.sqrt(rng.uniform(0, 1, 4000)), rng.uniform(-np.pi, np.pi, 4000)
    disc = np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros(4000)])
    assert footprint(disc).symmetry == "continuous"
    bar = _box_points(0.12, 0.03, 0.0)
    leg = _box_points(0.03, 0.09, 0.0) + [0.045, 0.045, 0.0]
    assert footprint(np.vstack([bar, leg])).symmetry == 1
