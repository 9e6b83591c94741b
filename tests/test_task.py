import dataclasses

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dqpipe.task import (
    CONTINUOUS,
    EpisodeSpec,
    ObjectInfo,
    episode_list,
    equivalent_angle_error,
    grasp_target,
    nearest_equivalent_target,
    nearest_equivalent_yaw,
    spawn_quat_xyzw,
    target_switch_margin,
    tcp_yaw,
    tilt_rad,
    turned_to_switch_margin,
    wrap_angle,
)

BOX = ObjectInfo("003_cracker_box", None, (0.0, 0.0, 0.0, 1.0), 0.05, 0.1, 0.3, 2)
CAN = ObjectInfo("005_tomato_soup_can", None, tuple(Rotation.from_euler("x", 0.4).as_quat()), 0.05, 0.1, 0.0, CONTINUOUS)


def test_episode_list_is_fixed_and_balanced():
    ids = ["a", "b", "c"]
    first = episode_list(7, 9, ids, (0.0, -0.5), (0.1, 0.1))
    assert first == episode_list(7, 9, ids, (0.0, -0.5), (0.1, 0.1))
    assert [s.object_id for s in first] == ids * 3
    assert all(abs(s.position_xy_m[0]) <= 0.1 and abs(s.position_xy_m[1] + 0.5) <= 0.1 for s in first)
    assert first != episode_list(8, 9, ids, (0.0, -0.5), (0.1, 0.1))


# The hand of the scene closes along the TCP's -x (offset ≈ π); the others stand for any other hand.
@pytest.mark.parametrize("closing_yaw_offset_rad", [np.pi / 2, np.pi, np.pi - 1.6e-7, 0.0, 0.3, -0.7, 2.0])
def test_grasp_target_points_down_across_the_principal_axis(closing_yaw_offset_rad):
    quat = spawn_quat_xyzw(BOX, 0.5)
    position, target = grasp_target(
        BOX, [0.1, -0.5, 0.05], quat, 0.0, reference_yaw_rad=0.8, grasp_depth_m=0.03,
        closing_yaw_offset_rad=closing_yaw_offset_rad)
    approach = Rotation.from_quat(target).apply([0, 0, 1])
    np.testing.assert_allclose(approach, [0, 0, -1], atol=1e-12)
    assert position[2] == pytest.approx(0.1 - 0.03)
    # Closing direction = TCP x turned by the offset about the TCP's z: perpendicular to the box's long axis (yaw
    # 0.3 + 0.5). Regression: the target's yaw subtracted the offset, but the TCP's z points down, so a turn c about
    # it is a turn -c about the table normal: the direction was off by 2c from perpendicular (0.56 at c = 0.3),
    # right only for offsets that are multiples of π/2.
    c = closing_yaw_offset_rad
    closing = Rotation.from_quat(target).apply([np.cos(c), np.sin(c), 0])
    long_axis = [np.cos(0.8), np.sin(0.8), 0]
    assert abs(np.dot(closing, long_axis)) < 1e-9
    # Two-fold symmetry: of yaw and yaw + π, the one nearest the reference (0.8; both equally near at c = π).
    assert abs(tcp_yaw(target) - 0.8) <= np.pi / 2 + 1e-9


def test_symmetric_yaw_choice():
    assert nearest_equivalent_yaw(0.1, CONTINUOUS, 2.0) == 2.0
    assert nearest_equivalent_yaw(0.1, 2, 3.0) == pytest.approx(0.1 + np.pi)
    assert nearest_equivalent_yaw(0.1, 1, 3.0) == pytest.approx(0.1)
    assert nearest_equivalent_yaw(0.1, 4, 1.5) == pytest.approx(0.1 + np.pi / 2)  # a square: a quarter turn


@given(st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi), st.sampled_from([1, 2, 4]))
def test_the_chosen_yaw_is_equivalent_and_never_further_than_the_symmetry_requires(yaw, reference, symmetry):
    chosen = nearest_equivalent_yaw(yaw, symmetry, reference)
    step = 2 * np.pi / symmetry
    turns = (chosen - yaw) / step
    assert turns == pytest.approx(round(turns), abs=1e-9)
    assert abs(chosen - reference) <= step / 2 + 1e-9


def test_tilt_is_measured_from_the_resting_orientation():
    assert tilt_rad(CAN, spawn_quat_xyzw(CAN, 1.2)) == pytest.approx(0.0, abs=1e-9)
    on_side = (Rotation.from_euler("y", np.pi / 2) * Rotation.from_quat(CAN.rest_quat_xyzw)).as_quat()
    assert tilt_rad(CAN, on_side) == pytest.approx(np.pi / 2)


def _down(yaw):
    """A grasp orientation: approach axis down, yaw about the table normal."""
    return (Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi)).as_quat()


def _angle(a, b):
    return (Rotation.from_quat(a).inv() * Rotation.from_quat(b)).magnitude()


ORIENTATIONS = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1)


@given(st.floats(-np.pi, np.pi), ORIENTATIONS, st.sampled_from([1, 2, 4]), st.integers(0, 3))
def test_the_equivalent_angle_is_the_nearest_of_the_equivalent_targets(yaw, tcp, symmetry, k):
    target = _down(yaw)
    tcp = np.array(tcp) / np.linalg.norm(tcp)
    expected = min(_angle(tcp, _down(yaw + 2 * np.pi * j / symmetry)) for j in range(symmetry))
    assert equivalent_angle_error(tcp, target, symmetry) == pytest.approx(expected, abs=1e-6)
    # The same against any of the equivalent targets; at one of them, zero.
    turned = _down(yaw + 2 * np.pi * k / symmetry)
    assert equivalent_angle_error(tcp, turned, symmetry) == pytest.approx(expected, abs=1e-6)
    assert equivalent_angle_error(turned, target, symmetry) == pytest.approx(0.0, abs=1e-6)
    # A round footprint forgives any yaw: never more than an n-fold one, and only the tilt is left.
    assert equivalent_angle_error(tcp, target, CONTINUOUS) <= expected + 1e-6
    tilt = np.arccos(np.clip(-Rotation.from_quat(tcp).apply([0, 0, 1])[2], -1, 1))
    assert equivalent_angle_error(tcp, target, CONTINUOUS) == pytest.approx(tilt, abs=1e-6)


@given(st.floats(-np.pi, np.pi), ORIENTATIONS, st.sampled_from([1, 2, 4, CONTINUOUS]))
def test_the_nearest_equivalent_target_is_equivalent_and_at_the_equivalent_angle(yaw, tcp, symmetry):
    target = _down(yaw)
    tcp = np.array(tcp) / np.linalg.norm(tcp)
    nearest = nearest_equivalent_target(tcp, target, symmetry)
    # The same grasp under the footprint's symmetry: approach axis down, yaw turned by a multiple of 2π/n.
    np.testing.assert_allclose(Rotation.from_quat(nearest).apply([0, 0, 1]), [0, 0, -1], atol=1e-9)
    if symmetry != CONTINUOUS:
        turns = wrap_angle(tcp_yaw(nearest) - yaw) / (2 * np.pi / symmetry)
        assert turns == pytest.approx(round(turns), abs=1e-6)
    # The plain angle to it is the equivalent angle to the target, and it is its own nearest equivalent.
    assert _angle(tcp, nearest) == pytest.approx(equivalent_angle_error(tcp, target, symmetry), abs=1e-6)
    assert equivalent_angle_error(tcp, nearest, symmetry) == pytest.approx(_angle(tcp, nearest), abs=1e-6)


def test_the_nearest_equivalent_target_is_the_target_itself_where_nothing_is_nearer():
    target = _down(0.4)
    for symmetry in (1, 2, 4):
        assert np.array_equal(nearest_equivalent_target(_down(0.5), target, symmetry), target)
    assert np.array_equal(nearest_equivalent_target(_down(0.4 + np.pi), target, 1), target)
    # A box seen from the other side: the half-turned grasp.
    assert tcp_yaw(nearest_equivalent_target(_down(0.4 + np.pi - 0.1), target, 2)) == pytest.approx(wrap_angle(0.4 + np.pi))


def test_a_box_grasped_the_other_way_round_is_no_error_to_the_equivalent_angle():
    # The evaluation episodes where the task's target jumped: a box at the switch, grasped turned by π.
    target, grasped = _down(np.pi / 2), _down(-np.pi / 2 + 0.02)
    assert _angle(grasped, target) == pytest.approx(np.pi - 0.02)
    assert equivalent_angle_error(grasped, target, 2) == pytest.approx(0.02)
    assert equivalent_angle_error(grasped, target, 1) == pytest.approx(np.pi - 0.02)


@given(st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi), st.sampled_from([2, 4]))
def test_the_switch_margin_is_how_far_the_object_may_turn_before_the_target_jumps(object_yaw, reference, symmetry):
    def target_yaw(yaw):
        return tcp_yaw(grasp_target(dataclasses.replace(BOX, symmetry=symmetry), [0.0, -0.5, 0.05],
                                    spawn_quat_xyzw(BOX, yaw), 0.0, reference_yaw_rad=reference,
                                    grasp_depth_m=0.03, closing_yaw_offset_rad=np.pi / 2)[1])

    def jumps(turn):
        """Whether the target, with the object turned by ``turn``, does not simply turn with it."""
        return abs(wrap_angle(target_yaw(object_yaw + turn) - target_yaw(object_yaw) - turn)) > 1e-6

    margin = target_switch_margin(_down(target_yaw(object_yaw)), symmetry, reference)
    assert -1e-9 <= margin <= np.pi / symmetry + 1e-9
    assume(margin > 1e-6)
    offset = wrap_angle(target_yaw(object_yaw) - reference)
    # Turned by less than the margin either way, the target turns with the object; past it, on the near side, it
    # jumps (by 2π/n).
    assert not jumps(0.99 * margin) and not jumps(-0.99 * margin)
    for side in ([np.sign(offset)] if abs(offset) > 1e-9 else [-1.0, 1.0]):
        assert jumps(side * (margin + 0.01))


@given(st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi), st.sampled_from([2, 4]), st.floats(0.0, 1.0))
def test_an_episode_turned_to_a_switch_margin_has_its_target_that_far_from_the_jump(object_yaw, reference, symmetry, share):
    info = dataclasses.replace(BOX, symmetry=symmetry)

    def target(yaw):
        return grasp_target(info, [0.0, -0.5, 0.05], spawn_quat_xyzw(info, yaw), 0.0, reference_yaw_rad=reference,
                            grasp_depth_m=0.03, closing_yaw_offset_rad=np.pi / 2)[1]

    wanted = share * np.pi / symmetry
    spec = EpisodeSpec(info.id, (0.0, -0.5), object_yaw)
    turned = turned_to_switch_margin(spec, target(object_yaw), symmetry, reference, wanted)
    assert turned.object_id == spec.object_id and turned.position_xy_m == spec.position_xy_m
    margin = target_switch_margin(target(turned.yaw_rad), symmetry, reference)
    # At a margin of 0 the target may have jumped to the other side: the margin is 0 either way.
    assert margin == pytest.approx(wanted, abs=1e-6)


def test_no_switch_margin_where_the_target_never_jumps():
    assert np.isnan(target_switch_margin(_down(0.3), 1, 0.0))
    assert np.isnan(target_switch_margin(_down(0.3), CONTINUOUS, 0.0))
    assert target_switch_margin(_down(np.pi / 2 - 0.01), 2, 0.0) == pytest.approx(0.01)
