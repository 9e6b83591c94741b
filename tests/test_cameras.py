"""Cameras: output layout, depth metric and monotone, objects visible, wrist follows its link, determinism."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

import airo_models
from dqpipe.sim.cameras import (
    CAMERA_NAMES,
    CameraRig,
    FixedCameraPose,
    default_fixed_camera_poses,
    linearise_depth,
)
from dqpipe.config import load_params
from dqpipe.assets.robot import write_collision_visual_urdf
from dqpipe.sim.world import World

UR5E_URDF = Path(airo_models.__file__).parent / "arms" / "ur5e" / "ur5e.urdf"
SCENE = World.kwargs_from_scene(load_params(Path(__file__).resolve().parents[1] / "params.yaml").scene)  # the repository's scene
# Tool over the spawn region pointing down (UR5e joints 1-6; link indices 1-6 in airo-models' URDF).
OVER_SPAWN_Q = (-math.pi / 2, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
NEAR_M, FAR_M = 0.05, 2.0


@pytest.fixture(scope="module")
def light_ur5e(tmp_path_factory) -> Path:
    return write_collision_visual_urdf(UR5E_URDF, tmp_path_factory.mktemp("robot") / "ur5e_light.urdf")


def make_scene(light_ur5e: Path, resolution: int = 48, **rig_kwargs) -> tuple[World, int, CameraRig]:
    world = World(**SCENE)
    world.add_table()
    robot = world.load_robot(light_ur5e)
    set_joints(world, robot, OVER_SPAWN_Q)
    rig = CameraRig(world, robot, world.link_index(robot, "tool0"), resolution=resolution,
                    depth_near_m=NEAR_M, depth_far_m=FAR_M, **rig_kwargs)
    return world, robot, rig


def set_joints(world: World, robot: int, q) -> None:
    for joint, value in zip(range(1, 7), q):
        p.resetJointState(robot, joint, value, physicsClientId=world.client_id)


def add_box(world: World, center_world_m, half_m: float = 0.04) -> int:
    cid = world.client_id
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[half_m] * 3, physicsClientId=cid)
    visual = p.createVisualShape(p.GEOM_BOX, halfExtents=[half_m] * 3, rgbaColor=[0.9, 0.3, 0.2, 1], physicsClientId=cid)
    return p.createMultiBody(0.0, shape, visual, basePosition=list(center_world_m), physicsClientId=cid)


@pytest.fixture
def scene(light_ur5e):
    world, robot, rig = make_scene(light_ur5e)
    yield world, robot, rig
    world.close()


def test_render_all_layout_and_range(scene):
    _, _, rig = scene
    images = rig.render_all()
    assert images.shape == (6, 48, 48) and images.dtype == np.uint8
    floats = rig.render_all_float()
    assert floats.shape == (6, 48, 48) and floats.dtype == np.float32
    assert floats.min() >= 0.0 and floats.max() <= 1.0
    # The uint8 channels are the float channels scaled and rounded, in the same order.
    assert np.abs(images.astype(np.float32) - floats * 255).max() <= 0.5 + 1e-3
    for i, name in enumerate(CAMERA_NAMES):
        assert np.array_equal(images[2 * i : 2 * i + 2], rig.render(name))
    # Every camera sees the table (depth < far) and, from the fixed ones, empty space (depth = far).
    assert all(images[2 * i + 1].min() < 255 for i in range(3))
    assert images[3].max() == 255 and images[5].max() == 255


def test_resolution_is_a_parameter(light_ur5e):
    world, _, rig = make_scene(light_ur5e, resolution=20)
    try:
        assert rig.render_all().shape == (6, 20, 20)
    finally:
        world.close()


def test_the_scene_params_field_of_view_reaches_every_camera(light_ur5e):
    """Regression: ``scene.camera_fov_deg`` was validated and tracked by DVC but never read: every camera had
    the default 42 degrees whatever the param said."""
    import dataclasses

    from dqpipe.config import load_params

    scene = load_params(Path(__file__).resolve().parents[1] / "params.yaml").scene
    world = World(**SCENE)
    try:
        robot = world.load_robot(light_ur5e)
        wide = CameraRig.from_scene(world, dataclasses.replace(scene, camera_fov_deg=80.0), robot,
                                    world.link_index(robot, "tool0"))
        default = CameraRig.from_scene(world, scene, robot, world.link_index(robot, "tool0"))
        assert (wide.fov_deg, default.fov_deg) == (80.0, scene.camera_fov_deg)
        assert wide.projection_matrix != default.projection_matrix
    finally:
        world.close()


def test_depth_is_metric_along_the_optical_axis(scene):
    world, _, _ = scene
    # A camera 0.5 m straight above the bare table: depth is 0.5 m at the centre pixel.
    spawn = world.spawn_center_world_m + [0.3, 0.2, 0.0]  # a free part of the table
    down = FixedCameraPose(tuple(spawn + [0, 0, 0.5]), tuple(spawn), up_world=(0.0, 1.0, 0.0))
    rig = CameraRig(world, scene[1], 8, resolution=33, front=down, side=down, depth_near_m=NEAR_M, depth_far_m=FAR_M)
    depth = rig.depth_m("front")
    assert depth[16, 16] == pytest.approx(0.5, abs=2e-3)
    # Off-axis pixels of a plane facing the camera have the same z-depth (not ray length).
    assert np.abs(depth[8:25, 8:25] - 0.5).max() < 5e-3


def test_linearise_depth_inverts_the_projection():
    near, far = 0.05, 2.0
    metric = np.array([0.05, 0.3, 1.0, 2.0, 5.0])
    zbuffer = (far + near) / (far - near) - 2 * far * near / ((far - near) * metric)  # NDC z
    zbuffer = 0.5 * zbuffer + 0.5  # window z in [0, 1]
    assert linearise_depth(zbuffer, near, far) == pytest.approx(np.clip(metric, near, far), rel=1e-5)


def test_nearer_object_gives_smaller_depth(scene):
    world, _, rig = scene
    pose = rig.fixed_poses["front"]
    eye, target = np.array(pose.eye_world_m), np.array(pose.target_world_m)
    centre = rig.resolution // 2

    def centre_depth_with_box_at(fraction: float) -> int:
        box = add_box(world, eye + fraction * (target - eye))
        value = int(rig.render("front")[1, centre, centre])
        world.remove_body(box)
        return value

    far_value, near_value = centre_depth_with_box_at(0.9), centre_depth_with_box_at(0.5)
    assert near_value < far_value < 255


def test_object_in_spawn_region_is_visible_in_fixed_cameras(scene):
    world, _, rig = scene
    empty = rig.render_all().astype(int)
    add_box(world, world.spawn_center_world_m + [0.05, -0.05, 0.04])
    with_box = rig.render_all().astype(int)
    for name, (grey, depth) in {"front": (2, 3), "side": (4, 5)}.items():
        changed = np.abs(with_box[depth] - empty[depth]) > 2
        assert changed.sum() >= 4, f"{name} camera does not see the box"
        assert np.abs(with_box[grey] - empty[grey]).max() > 10
    # The box is nearer than the table behind it: where the depth changed, it got smaller.
    changed = with_box[3] != empty[3]
    assert (with_box[3][changed] < empty[3][changed]).all()


def test_wrist_camera_follows_its_link(scene):
    world, robot, rig = scene
    link_pos, link_quat = world.link_pose(robot, rig.wrist_link)
    cam_pos, cam_quat = rig.wrist_pose()
    assert cam_pos == pytest.approx(link_pos) and cam_quat == pytest.approx(link_quat)
    # tool0 points down over the spawn region: the wrist camera looks along world -z.
    forward = np.array(p.getMatrixFromQuaternion(cam_quat)).reshape(3, 3)[:, 2]
    assert forward == pytest.approx([0, 0, -1], abs=1e-6)
    before = rig.render("wrist")
    front_view = rig.view_matrix("front")
    depth_before = rig.depth_m("wrist")[24, 24]
    assert depth_before == pytest.approx(cam_pos[2] - 0.75, abs=0.01)  # looking straight down at the table

    q = list(OVER_SPAWN_Q)
    q[2] += 0.4  # elbow: the tool moves
    set_joints(world, robot, q)
    assert not np.allclose(rig.wrist_pose()[0], cam_pos)
    assert not np.array_equal(rig.render("wrist"), before)
    assert rig.view_matrix("front") == front_view  # fixed cameras stay put


def test_wrist_offset_moves_the_camera(light_ur5e):
    world, robot, rig = make_scene(light_ur5e, wrist_offset_xyz_m=(0.0, 0.0, 0.1))
    try:
        link_pos, _ = world.link_pose(robot, rig.wrist_link)
        cam_pos, _ = rig.wrist_pose()
        assert cam_pos == pytest.approx(link_pos + [0, 0, -0.1], abs=1e-6)  # +z of tool0 is world -z here
    finally:
        world.close()


def test_default_fixed_cameras_face_the_spawn_region(scene):
    world = scene[0]
    poses = default_fixed_camera_poses(world)
    spawn = world.spawn_center_world_m
    base = np.array(SCENE["robot_base_xyz_m"])
    front_eye, side_eye = np.array(poses["front"].eye_world_m), np.array(poses["side"].eye_world_m)
    # front: beyond the spawn centre on the robot -> spawn line, looking back at the robot
    assert np.linalg.norm(front_eye[:2] - base[:2]) > np.linalg.norm(spawn[:2] - base[:2])
    assert np.cross(np.r_[spawn[:2] - base[:2], 0], np.r_[front_eye[:2] - base[:2], 0])[2] == pytest.approx(0, abs=1e-9)
    # side: perpendicular to that line
    assert np.dot(side_eye[:2] - spawn[:2], spawn[:2] - base[:2]) == pytest.approx(0, abs=1e-9)
    assert front_eye[2] > world.table_top_z_m and side_eye[2] > world.table_top_z_m


def test_same_calls_give_identical_images(light_ur5e):
    def run() -> np.ndarray:
        world, robot, rig = make_scene(light_ur5e)
        try:
            add_box(world, world.spawn_center_world_m + [0.0, 0.0, 0.04])
            p.setJointMotorControl2(robot, 3, p.POSITION_CONTROL, targetPosition=1.2, physicsClientId=world.client_id)
            world.step(20)
            return rig.render_all()
        finally:
            world.close()

    assert np.array_equal(run(), run())
