"""World: bodies, poses in the URDF frame, contacts, frame conversions, state and determinism."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

import airo_models
from dqpipe.errors import AssetError
from dqpipe.config import load_params
from dqpipe.assets.robot import write_collision_visual_urdf
from dqpipe.sim.world import World

UR5E_URDF = Path(airo_models.__file__).parent / "arms" / "ur5e" / "ur5e.urdf"
SCENE = World.kwargs_from_scene(load_params(Path(__file__).resolve().parents[1] / "params.yaml").scene)  # the repository's scene
BOX_HALF_M = 0.03
# A box whose centre of mass sits 2 cm off its URDF frame: catches COM-vs-link-frame mix-ups.
BOX_URDF = f"""<?xml version="1.0"?>
<robot name="box"><link name="box">
  <inertial><origin xyz="0.02 0 0"/><mass value="0.2"/>
    <inertia ixx="1e-4" iyy="1e-4" izz="1e-4" ixy="0" ixz="0" iyz="0"/></inertial>
  <visual><geometry><box size="{2 * BOX_HALF_M} {2 * BOX_HALF_M} {2 * BOX_HALF_M}"/></geometry></visual>
  <collision><geometry><box size="{2 * BOX_HALF_M} {2 * BOX_HALF_M} {2 * BOX_HALF_M}"/></geometry></collision>
</link></robot>
"""


@pytest.fixture(scope="module")
def box_urdf(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("objects") / "box.urdf"
    path.write_text(BOX_URDF)
    return path


@pytest.fixture(scope="module")
def light_ur5e(tmp_path_factory) -> Path:
    return write_collision_visual_urdf(UR5E_URDF, tmp_path_factory.mktemp("robot") / "ur5e_light.urdf")


@pytest.fixture
def world():
    with World(**SCENE) as w:
        yield w


def test_table_top_is_at_the_configured_height(world, box_urdf):
    table = world.add_table(lateral_friction=0.8)
    spawn = world.spawn_center_world_m
    box = world.load_object(box_urdf, spawn + [0, 0, 0.10])
    world.step(240)
    pos, quat = world.body_pose(box)
    assert pos[2] == pytest.approx(0.75 + BOX_HALF_M, abs=2e-3)
    assert pos[:2] == pytest.approx(spawn[:2], abs=1e-3)
    assert p.getDynamicsInfo(table, -1, physicsClientId=world.client_id)[1] == pytest.approx(0.8)


def test_load_and_remove_change_the_bodies(world, box_urdf):
    before = world.body_ids()
    box = world.load_object(box_urdf, (0, 0, 2))
    assert world.body_ids() == sorted(before + [box])
    world.remove_body(box)
    assert world.body_ids() == before


def test_missing_urdf_is_a_user_error(world, tmp_path):
    with pytest.raises(AssetError, match="not found"):
        world.load_object(tmp_path / "nope.urdf", (0, 0, 1))


def test_body_pose_is_the_urdf_frame_not_the_centre_of_mass(world, box_urdf):
    quat = p.getQuaternionFromEuler([0.1, -0.2, 0.7])
    box = world.load_object(box_urdf, (0.3, -0.2, 1.5), quat)
    pos, q = world.body_pose(box)
    assert pos == pytest.approx([0.3, -0.2, 1.5], abs=1e-6)
    assert abs(np.dot(q, quat)) == pytest.approx(1.0, abs=1e-6)
    world.set_body_pose(box, (1.0, 2.0, 3.0), (0, 0, 0, 1))
    pos, q = world.body_pose(box)
    assert pos == pytest.approx([1.0, 2.0, 3.0], abs=1e-6)
    com = p.getBasePositionAndOrientation(box, physicsClientId=world.client_id)[0]
    assert com == pytest.approx([1.02, 2.0, 3.0], abs=1e-6)


def test_contacts_with_the_table_and_none_with_a_far_body(world, box_urdf):
    table = world.add_table()
    box = world.load_object(box_urdf, world.spawn_center_world_m + [0, 0, BOX_HALF_M + 0.005])
    far = world.load_object(box_urdf, (3.0, 3.0, 3.0), fixed=True)
    world.step(60)
    touching = world.contacts(box, table)
    assert touching, "a box resting on the table touches it"
    assert all(c.body_a == box and c.body_b == table for c in touching)
    assert all(c.normal_on_b[2] > 0.99 for c in touching)  # on the table (B), pointing up to the box (A)
    assert sum(c.normal_force_n for c in touching) == pytest.approx(0.2 * 9.81, rel=0.05)
    assert world.contacts(box, far) == []
    assert world.contacts(box, link_a=-1)  # any body, root link


def test_robot_base_does_not_collide_with_the_table(world, light_ur5e):
    table = world.add_table()
    robot = world.load_robot(light_ur5e)
    world.step(10)
    assert world.contacts(robot, table) == []
    pos, quat = world.body_pose(robot)
    assert pos == pytest.approx(SCENE["robot_base_xyz_m"], abs=1e-9)
    assert world.link_index(robot, "tool0") == 8
    with pytest.raises(KeyError, match="tool0"):
        world.link_index(robot, "no_such_link")


def test_an_object_off_the_table_lands_on_the_ground(box_urdf):
    """Regression: with no ground, an object the gripper threw off the table fell until the task ended (grasp lifts
    of -29 to -53 m in the evaluation's rows)."""
    with World(**SCENE) as world:
        world.add_table()
        ground = world.add_ground()
        box = world.load_object(box_urdf, world.spawn_center_world_m + [0.0, -1.0, 0.10])  # past the table's edge
        world.step(2 * 240)
        pos, _ = world.body_pose(box)
        assert pos[2] == pytest.approx(SCENE["ground_z_m"] + BOX_HALF_M, abs=2e-3)
        assert world.contacts(box, ground)
        with pytest.raises(RuntimeError, match="already"):
            world.add_ground()


def _render_below_the_table(world: World) -> tuple[np.ndarray, np.ndarray]:
    """A camera beside the table looking down past its edge at the ground: colour and depth."""
    view = p.computeViewMatrix([1.5, -0.5, 1.2], [0.0, -0.5, 0.0], [0, 0, 1], physicsClientId=world.client_id)
    projection = p.computeProjectionMatrixFOV(70, 1.0, 0.05, 4.0, physicsClientId=world.client_id)
    _, _, rgb, depth, _ = p.getCameraImage(48, 48, view, projection, renderer=p.ER_TINY_RENDERER,
                                           physicsClientId=world.client_id)
    return np.asarray(rgb), np.asarray(depth)


def test_no_camera_sees_the_ground():
    """The ground only stops falling bodies: the images are those of a world without it (PyBullet draws a body that has
    no visual from its collision shape; a fully transparent visual is skipped)."""
    images = []
    for with_ground in (False, True):
        with World(**SCENE) as world:
            world.add_table()
            if with_ground:
                world.add_ground()
            images.append(_render_below_the_table(world))
    (rgb, depth), (rgb_ground, depth_ground) = images
    assert np.array_equal(rgb, rgb_ground) and np.array_equal(depth, depth_ground)
    assert (depth < 1.0).any() and (depth == 1.0).any()  # the view holds the table and empty space below it


def test_frame_conversions_round_trip_and_yaw():
    with World(**SCENE, robot_base_yaw_rad=math.pi / 2) as w:
        base = np.array([[0.0, -0.5, 0.0], [0.1, 0.2, 0.3]])
        world_xyz = w.base_to_world(base)
        # Yaw +90 deg: base +x is world +y, base -y is world +x.
        assert world_xyz[0] == pytest.approx([0.5, 0.0, 0.75])
        assert w.world_to_base(world_xyz) == pytest.approx(base)
        assert w.spawn_center_world_m == pytest.approx([0.5, 0.0, 0.75])
        pos_w, quat_w = w.pose_base_to_world([0.1, 0.2, 0.3], [0, 0, 0, 1])
        assert pos_w == pytest.approx(world_xyz[1])
        assert abs(quat_w[2]) == pytest.approx(math.sin(math.pi / 4))
        pos_b, quat_b = w.pose_world_to_base(pos_w, quat_w)
        assert pos_b == pytest.approx([0.1, 0.2, 0.3])
        assert abs(quat_b[3]) == pytest.approx(1.0)
    with World(**SCENE) as w:  # no yaw: a pure translation
        assert w.world_to_base([0.0, -0.5, 0.75]) == pytest.approx([0.0, -0.5, 0.0])


def test_save_and_restore_state(world, box_urdf):
    world.add_table()
    box = world.load_object(box_urdf, world.spawn_center_world_m + [0, 0, 0.3])
    state = world.save_state()
    world.step(100)
    moved = world.body_pose(box)[0]
    world.restore_state(state)
    assert world.body_pose(box)[0] == pytest.approx(world.spawn_center_world_m + [0, 0, 0.3])
    world.step(100)
    assert world.body_pose(box)[0] == pytest.approx(moved, abs=1e-12)
    world.remove_state(state)


def test_same_calls_give_identical_states(box_urdf, light_ur5e):
    def run() -> np.ndarray:
        with World(**SCENE) as w:
            w.add_table()
            robot = w.load_robot(light_ur5e)
            box = w.load_object(box_urdf, w.spawn_center_world_m + [0.01, 0, 0.2], p.getQuaternionFromEuler([0.3, 0.2, 0.1]))
            p.setJointMotorControl2(robot, 2, p.POSITION_CONTROL, targetPosition=-1.0, physicsClientId=w.client_id)
            w.step(200)
            return np.concatenate([*w.body_pose(box), *w.link_pose(robot, 8)])

    assert np.array_equal(run(), run())


def test_two_worlds_are_independent(box_urdf):
    with World(**SCENE) as a, World(**SCENE) as b:
        assert a.client_id != b.client_id
        a.load_object(box_urdf, (0, 0, 1))
        assert len(a.body_ids()) == 1 and b.body_ids() == []


def test_collision_visual_copy_uses_only_collision_geometry(light_ur5e):
    root = ET.parse(light_ur5e).getroot()
    meshes = [m.get("filename") for v in root.iter("visual") for m in v.iter("mesh")]
    assert meshes and all("/collision/" in m and Path(m).is_file() for m in meshes)
    assert not any("/visual/" in m.get("filename") for m in root.iter("mesh"))
