import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dqpipe.task import (
    CONTINUOUS,
    ObjectInfo,
    episode_list,
    grasp_target,
    nearest_equivalent_yaw,
    spawn_quat_xyzw,
    tcp_yaw,
    tilt_rad,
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


def test_grasp_target_points_down_across_the_principal_axis():
    quat = spawn_quat_xyzw(BOX, 0.5)
    position, target = grasp_target(
        BOX, [0.1, -0.5, 0.05], quat, 0.0, reference_yaw_rad=0.8, grasp_depth_m=0.03, closing_yaw_offset_rad=np.pi / 2
    )
    approach = Rotation.from_quat(target).apply([0, 0, 1])
    np.testing.assert_allclose(approach, [0, 0, -1], atol=1e-12)
    assert position[2] == pytest.approx(0.1 - 0.03)
    # Closing direction = TCP x turned by the offset: perpendicular to the box's long axis (yaw 0.3 + 0.5).
    closing = Rotation.from_quat(target).apply([np.cos(np.pi / 2), np.sin(np.pi / 2), 0])
    long_axis = [np.cos(0.8), np.sin(0.8), 0]
    assert abs(np.dot(closing, long_axis)) < 1e-9
    # Two-fold symmetry: of yaw and yaw + π, the one nearest the reference (0.8).
    assert abs(tcp_yaw(target) - 0.8) < np.pi / 2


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
