"""Property tests of dqpipe.dq against independent rotation-matrix maths (pytransform3d)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from pytransform3d import rotations as pr

from dqpipe import dq

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_subnormal=False)
positions = arrays(np.float64, 3, elements=st.floats(-2.0, 2.0, allow_nan=False, allow_subnormal=False))


@st.composite
def unit_quats_xyzw(draw):
    q = draw(arrays(np.float64, 4, elements=finite))
    norm = np.linalg.norm(q)
    if norm < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
        norm = 1.0
    return q / norm


@st.composite
def poses(draw):
    return draw(positions), draw(unit_quats_xyzw())


@st.composite
def dual_quats(draw):
    return dq.from_pose(*draw(poses()))


def matrix(position, quat_xyzw):
    """4x4 transform by pytransform3d, an implementation independent of dqpipe.dq."""
    m = np.eye(4)
    m[:3, :3] = pr.matrix_from_quaternion(np.asarray(quat_xyzw)[[3, 0, 1, 2]])
    m[:3, 3] = position
    return m


SETTINGS = settings(max_examples=200, deadline=None)


@SETTINGS
@given(dual_quats(), dual_quats(), dual_quats())
def test_mul_is_associative(a, b, c):
    np.testing.assert_allclose(dq.mul(dq.mul(a, b), c), dq.mul(a, dq.mul(b, c)), atol=1e-12)


@SETTINGS
@given(dual_quats())
def test_identity_is_neutral(a):
    np.testing.assert_allclose(dq.mul(dq.IDENTITY, a), a, atol=1e-15)
    np.testing.assert_allclose(dq.mul(a, dq.IDENTITY), a, atol=1e-15)


@SETTINGS
@given(dual_quats(), dual_quats())
def test_conj_reverses_products(a, b):
    np.testing.assert_allclose(dq.conj(dq.mul(a, b)), dq.mul(dq.conj(b), dq.conj(a)), atol=1e-12)


@SETTINGS
@given(poses())
def test_pose_round_trip(pose):
    position, quat = pose
    back_position, back_quat = dq.to_pose(dq.from_pose(position, quat))
    np.testing.assert_allclose(back_position, position, atol=1e-12)
    np.testing.assert_allclose(back_quat, quat, atol=1e-15)


@SETTINGS
@given(poses())
def test_from_pose_equals_paper_eq8(pose):
    """q_r + ε ½ q_r q_t with t in the rotated frame (Eq. 8) is the same dual quaternion."""
    position, quat = pose
    q_r = quat[[3, 0, 1, 2]]
    t_body = np.linalg.inv(matrix(position, quat)[:3, :3]) @ position
    eq8_dual = 0.5 * dq._qmul(q_r, np.concatenate([[0.0], t_body]))
    np.testing.assert_allclose(dq.from_pose(position, quat), np.concatenate([q_r, eq8_dual]), atol=1e-12)


@SETTINGS
@given(dual_quats())
def test_diff_of_equal_poses_is_exact_identity(a):
    d = dq.diff(a, a)
    assert dq.rotation_angle(d) == 0.0
    assert dq.translation_distance(d) == 0.0
    np.testing.assert_allclose(d, dq.IDENTITY, atol=1e-15)


@SETTINGS
@given(dual_quats(), dual_quats())
def test_diff_is_conj_a_times_b(a, b):
    np.testing.assert_allclose(dq.diff(a, b), dq.mul(dq.conj(a), b), atol=1e-12)


@SETTINGS
@given(poses(), poses())
def test_theta_and_translation_match_rotation_matrices(pose_a, pose_b):
    """θ and the metric translation of diff(a, b) agree with T_a⁻¹ T_b computed by matrices."""
    t_ab = np.linalg.inv(matrix(*pose_a)) @ matrix(*pose_b)
    cos_angle = np.clip((np.trace(t_ab[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    # arccos loses precision near 0 and π; the axis-angle of pytransform3d is the reference there.
    expected_angle = pr.axis_angle_from_matrix(t_ab[:3, :3])[3]
    d = dq.diff(dq.from_pose(*pose_a), dq.from_pose(*pose_b))
    assert abs(dq.rotation_angle(d) - expected_angle) < 1e-9 or abs(np.cos(dq.rotation_angle(d)) - cos_angle) < 1e-12
    np.testing.assert_allclose(dq.translation(d), t_ab[:3, 3], atol=1e-9)


@SETTINGS
@given(dual_quats())
def test_theta_same_for_q_and_minus_q(a):
    angle = dq.rotation_angle(a)
    assert 0.0 <= angle <= np.pi
    assert dq.rotation_angle(-a) == angle


@SETTINGS
@given(poses(), poses())
def test_d_is_half_the_euclidean_distance(pose_a, pose_b):
    d = dq.translation_distance(dq.diff(dq.from_pose(*pose_a), dq.from_pose(*pose_b)))
    np.testing.assert_allclose(d, 0.5 * np.linalg.norm(pose_b[0] - pose_a[0]), atol=1e-12)


def test_paper_formula_without_abs_exceeds_pi():
    """Documents why rotation_angle uses |Re P|: the printed formula gives 2π − θ for −q."""
    a = dq.from_pose([0, 0, 0], [0.0, 0.0, np.sin(0.3), np.cos(0.3)])  # θ = 0.6 rad
    printed = 2.0 * np.arctan2(np.linalg.norm((-a)[1:4]), (-a)[0])
    assert printed > np.pi
    assert dq.rotation_angle(-a) == pytest.approx(0.6)


def test_batches_broadcast():
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(5, 7, 4))
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    positions = rng.normal(size=(5, 7, 3))
    a = dq.from_pose(positions, quats)
    assert a.shape == (5, 7, 8)
    b = dq.from_pose(positions[0, 0], quats[0, 0])  # broadcasts against the batch
    assert dq.diff(a, b).shape == (5, 7, 8)
    assert dq.rotation_angle(a).shape == (5, 7)
    single = dq.rotation_angle(dq.diff(a[2, 3], b))
    assert dq.rotation_angle(dq.diff(a, b))[2, 3] == pytest.approx(single, abs=1e-15)


def test_non_unit_rotation_is_refused():
    with pytest.raises(ValueError, match="not a unit quaternion"):
        dq.from_pose([0, 0, 0], [0, 0, 0, 2.0])
    with pytest.raises(ValueError, match="not a unit quaternion"):
        dq.rotation_angle(np.array([1.1, 0, 0, 0, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 8\)"):
        dq.mul(np.zeros(7), np.zeros(8))


@SETTINGS
@given(poses(), poses(), st.floats(-dq.UNIT_TOLERANCE, dq.UNIT_TOLERANCE), st.floats(-dq.UNIT_TOLERANCE, dq.UNIT_TOLERANCE))
def test_every_pair_of_accepted_poses_has_a_theta_and_d(pose_a, pose_b, off_a, off_b):
    """Regression: ``from_pose`` accepts a quaternion within UNIT_TOLERANCE of unit norm, but the difference of two
    such (norm up to ~2·tolerance off) was refused by ``rotation_angle`` and ``translation_distance``:
    ``rewards.dq_error`` raised for q = (0, 0, 0, 1 + 0.9e-6) against itself."""
    (p_a, q_a), (p_b, q_b) = pose_a, pose_b
    # Scaled to just inside the tolerance (the float of (1 + off) times a unit quaternion may land a hair past it).
    a = dq.from_pose(p_a, q_a * (1 + 0.999 * off_a))
    b = dq.from_pose(p_b, q_b * (1 + 0.999 * off_b))
    difference = dq.diff(a, b)
    theta, d = dq.rotation_angle(difference), dq.translation_distance(difference)
    exact = dq.diff(dq.from_pose(p_a, q_a), dq.from_pose(p_b, q_b))
    # θ does not depend on the norms; d (metres) moves by a few parts per million of the positions.
    assert theta == pytest.approx(dq.rotation_angle(exact), abs=1e-9)
    assert d == pytest.approx(dq.translation_distance(exact), rel=2e-5, abs=1e-5)


def test_the_difference_of_a_pose_just_inside_the_tolerance_with_itself():
    from dqpipe import rewards

    q = [0.0, 0.0, 0.0, 1 + 0.9e-6]
    error = rewards.dq_error([0, 0, 0], q, [0.1, 0, 0], q)
    assert (error.theta, error.d) == (pytest.approx(0.0), pytest.approx(0.05, rel=1e-5))
