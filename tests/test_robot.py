"""The combined UR5e + Robotiq 3F + wrist camera URDF: loads, names, relocatable, light meshes pay off."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pybullet as p
import pytest

from dqpipe.assets.robot import ARM_JOINTS, build_robot_urdf



@pytest.fixture(scope="module")
def robotiq_root(scene_assets) -> Path:
    """The Robotiq archive fetched from the offline mirror for the session's scene (tests/conftest.py)."""
    return scene_assets.robotiq_root


@pytest.fixture(scope="module")
def light_dir(robotiq_root, tmp_path_factory) -> Path:
    return build_robot_urdf(robotiq_root, tmp_path_factory.mktemp("light") / "robot", light_meshes=True).parent


@pytest.fixture(scope="module")
def full_dir(robotiq_root, tmp_path_factory) -> Path:
    return build_robot_urdf(robotiq_root, tmp_path_factory.mktemp("full") / "robot", light_meshes=False).parent


@pytest.fixture
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


def _load(client, urdf: Path) -> tuple[int, dict[str, int], dict[str, int]]:
    robot = p.loadURDF(str(urdf), useFixedBase=True, physicsClientId=client)
    joints, links = {}, {}
    for j in range(p.getNumJoints(robot, physicsClientId=client)):
        info = p.getJointInfo(robot, j, physicsClientId=client)
        joints[info[1].decode()] = j
        links[info[12].decode()] = j
    return robot, joints, links


def _pose(client, robot, link) -> tuple[np.ndarray, np.ndarray]:
    state = p.getLinkState(robot, link, computeForwardKinematics=True, physicsClientId=client)
    rot = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
    return np.array(state[4]), rot


def test_urdf_loads_with_standard_arm_joints_and_frames(client, light_dir):
    robot, joints, links = _load(client, light_dir / "robot.urdf")
    for name in ARM_JOINTS:
        assert p.getJointInfo(robot, joints[name], physicsClientId=client)[2] == p.JOINT_REVOLUTE
    layout = json.loads((light_dir / "robot.json").read_text())
    assert layout["arm_joints"] == list(ARM_JOINTS)
    for key in ("tcp_link", "camera_link", "camera_optical_link", "flange_link", "palm_link"):
        assert layout[key] in links, key
    assert {"tcp", "wrist_camera", "wrist_camera_optical"} <= set(links)
    for finger, spec in layout["gripper"]["fingers"].items():
        assert len(spec["joints"]) == 3 and all(j in joints for j in spec["joints"]), finger
        assert all(link in links for link in spec["links"]), finger
    assert all(j in joints for j in layout["gripper"]["scissor_joints"])
    # frames weigh next to nothing (PyBullet would give a link without <inertial> 1 kg)
    assert p.getDynamicsInfo(robot, links["tcp"], physicsClientId=client)[0] < 1e-3


def _mesh_files(urdf: Path) -> list[str]:
    return [m.get("filename") for m in ET.parse(urdf).getroot().iter("mesh")]


@pytest.mark.parametrize("which", ["light_dir", "full_dir"])
def test_mesh_paths_are_relative_and_exist(which, request):
    out = request.getfixturevalue(which)
    files = _mesh_files(out / "robot.urdf")
    assert files
    for name in files:
        assert not Path(name).is_absolute() and "://" not in name and ".." not in Path(name).parts, name
        assert (out / name).is_file(), name
    assert "site-packages" not in (out / "robot.urdf").read_text()


def test_folder_still_loads_after_being_moved(client, robotiq_root, tmp_path):
    built = build_robot_urdf(robotiq_root, tmp_path / "a" / "robot", light_meshes=True).parent
    moved = tmp_path / "elsewhere" / "robot_moved"
    moved.parent.mkdir()
    shutil.move(str(built), str(moved))
    assert not built.exists()
    robot, _, links = _load(client, moved / "robot.urdf")
    shapes = p.getVisualShapeData(robot, physicsClientId=client)
    mesh_shapes = [s for s in shapes if s[2] == p.GEOM_MESH]
    assert len(mesh_shapes) >= 10
    assert all(Path(s[4].decode()).resolve().is_relative_to(moved.resolve()) for s in mesh_shapes)
    # collisions were loaded too: the palm has a collision shape
    assert p.getCollisionShapeData(robot, links["palm"], physicsClientId=client)


def test_arm_kinematics_match_airo_models(client, light_dir):
    from airo_models import get_urdf_path

    ours, joints, links = _load(client, light_dir / "robot.urdf")
    theirs, tjoints, tlinks = _load(client, Path(get_urdf_path("ur5e")))
    q = [0.3, -1.2, 1.4, -1.7, -1.5, 0.6]
    for name, angle in zip(ARM_JOINTS, q):
        p.resetJointState(ours, joints[name], angle, physicsClientId=client)
        p.resetJointState(theirs, tjoints[name], angle, physicsClientId=client)
    pos_a, rot_a = _pose(client, ours, links["tool0"])
    pos_b, rot_b = _pose(client, theirs, tlinks["tool0"])
    np.testing.assert_allclose(pos_a, pos_b, atol=1e-9)
    np.testing.assert_allclose(rot_a, rot_b, atol=1e-9)


def test_tcp_lies_between_the_fingertips_on_the_flange_axis(client, light_dir):
    robot, joints, links = _load(client, light_dir / "robot.urdf")
    layout = json.loads((light_dir / "robot.json").read_text())
    flange_pos, flange_rot = _pose(client, robot, links["tool0"])
    tcp_pos, tcp_rot = _pose(client, robot, links["tcp"])
    # the documented flange -> tcp transform is what PyBullet computes
    np.testing.assert_allclose(flange_rot.T @ (tcp_pos - flange_pos), layout["flange_to_tcp"]["xyz_m"], atol=1e-9)
    np.testing.assert_allclose(tcp_rot, flange_rot, atol=1e-9)
    approach = tcp_rot[:, 2]
    # open hand: the tcp is midway between the middle finger's distal phalanx and the pair opposite it
    fingers = layout["gripper"]["fingers"]
    tips = {}
    for name, spec in fingers.items():
        for joint in spec["joints"]:
            lo, hi = p.getJointInfo(robot, joints[joint], physicsClientId=client)[8:10]
            p.resetJointState(robot, joints[joint], lo if joint.endswith(("_1", "_2")) else hi, physicsClientId=client)
    for name, spec in fingers.items():
        lo, hi = p.getAABB(robot, links[spec["links"][3]], physicsClientId=client)
        tips[name] = (np.array(lo) + np.array(hi)) / 2
    centre = (tips["finger_middle"] + (tips["finger_1"] + tips["finger_2"]) / 2) / 2 - tcp_pos
    lateral = centre - (centre @ approach) * approach
    assert np.linalg.norm(lateral) < 0.005
    assert abs(centre @ approach) < 0.005
    # palm surface is behind the tcp, the fingertips' reach is beyond it
    palm_lo, palm_hi = p.getAABB(robot, links["palm"], physicsClientId=client)
    palm_front = max((np.array(c) - tcp_pos) @ approach for c in (palm_lo, palm_hi))
    assert palm_front < -0.03


def test_wrist_camera_looks_along_the_approach_axis(client, light_dir):
    robot, _, links = _load(client, light_dir / "robot.urdf")
    tcp_pos, tcp_rot = _pose(client, robot, links["tcp"])
    cam_pos, cam_rot = _pose(client, robot, links["wrist_camera_optical"])
    np.testing.assert_allclose(cam_rot[:, 2], tcp_rot[:, 2], atol=1e-9)  # optical +z forward = approach
    assert (tcp_pos - cam_pos) @ tcp_rot[:, 2] > 0.05  # the grasp centre is in front of the lens
    # image +y (down) points from the camera towards the gripper axis
    to_axis = tcp_pos - cam_pos
    to_axis -= (to_axis @ tcp_rot[:, 2]) * tcp_rot[:, 2]
    assert to_axis @ cam_rot[:, 1] > 0.05


def _visual_triangles(urdf: Path) -> int:
    root = ET.parse(urdf).getroot()
    total = 0
    for visual in root.iter("visual"):
        mesh = visual.find("geometry/mesh")
        if mesh is None:
            continue
        path = urdf.parent / mesh.get("filename")
        suffix = path.suffix.lower()
        if suffix == ".obj":
            total += sum(1 for line in path.read_text(errors="replace").splitlines() if line.startswith("f "))
        elif suffix == ".stl":
            import trimesh

            total += len(trimesh.load(path, force="mesh").faces)
        elif suffix == ".dae":
            total += sum(int(c) for c in re.findall(r'<(?:triangles|polylist)[^>]*count="(\d+)"', path.read_text()))
    return total


def test_light_meshes_cut_triangles(light_dir, full_dir):
    """The light meshes' point: far fewer triangles to render. What that saves in time is measured in
    benchmarks/bench_render.py (``--meshes light full``), not asserted here: timings on a shared machine are noise."""
    light_tris = _visual_triangles(light_dir / "robot.urdf")
    full_tris = _visual_triangles(full_dir / "robot.urdf")
    assert light_tris * 5 < full_tris, (light_tris, full_tris)
