"""The convert stage's library: real YCB scans from the offline mirror, real PyBullet."""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import tarfile
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
from PIL import Image

from dqpipe.assets.mesh import read_obj_groups, scan_files, write_render_texture
from dqpipe.assets.resting import remove_yaw_xyzw
from dqpipe.assets.ycb import convert_all, write_manifest
from dqpipe.config import ConvertParams
from dqpipe.errors import AssetError

OBJECT_IDS = ("061_foam_brick", "005_tomato_soup_can")
PARAMS = ConvertParams(decomposition="vhacd", render_triangles=800, vhacd_resolution=20000, drop_seconds=1.0, drop_height_m=0.01,
                       render_texture_px=512)

@pytest.fixture(scope="module")
def extract(asset_mirror):
    def extract_to(object_id: str, raw_root: Path) -> None:
        with tarfile.open(asset_mirror / "ycb" / "google" / f"{object_id}_google_16k.tgz") as archive:
            archive.extractall(raw_root, filter="data")

    return extract_to


@pytest.fixture(scope="module")
def converted(tmp_path_factory, extract):
    """Both objects converted once; (ycb root, manifest)."""
    root = tmp_path_factory.mktemp("ycb")
    for object_id in OBJECT_IDS:
        extract(object_id, root / "raw")
    manifest = convert_all(root / "raw", root / "objects", OBJECT_IDS, PARAMS)
    write_manifest(root / "objects.json", manifest)
    return root, manifest


def _client():
    cid = p.connect(p.DIRECT)
    p.setGravity(0, 0, -9.81, physicsClientId=cid)
    p.setTimeStep(1 / 240, physicsClientId=cid)
    return cid


def _load(root: Path, entry: dict, cid: int, xyz=(0, 0, 0), quat_xyzw=(0, 0, 0, 1)) -> int:
    return p.loadURDF(
        str(root / entry["paths"]["urdf"]), list(xyz), list(quat_xyzw),
        flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid,
    )


def _lowest_hull_point_m(root: Path, entry: dict, body: int, cid: int) -> float:
    """World z of the lowest collision vertex (PyBullet's base pose is the inertial frame: undo its turn)."""
    pos, inertial_xyzw = p.getBasePositionAndOrientation(body, physicsClientId=cid)
    local_xyzw = p.getDynamicsInfo(body, -1, physicsClientId=cid)[4]
    _, link_xyzw = p.multiplyTransforms([0, 0, 0], inertial_xyzw, [0, 0, 0], p.invertTransform([0, 0, 0], local_xyzw)[1])
    rot = np.array(p.getMatrixFromQuaternion(link_xyzw)).reshape(3, 3)
    points = np.vstack([h.vertices for h in read_obj_groups(root / entry["paths"]["collision"])])
    return float(np.min(points @ rot[2]) + pos[2])


def test_manifest_has_every_key(converted):
    root, manifest = converted
    on_disk = json.loads((root / "objects.json").read_text())
    assert set(on_disk["objects"]) == set(OBJECT_IDS)
    for entry in on_disk["objects"].values():
        for key in ("mass_kg", "size_m", "volume_m3", "triangles", "resting_pose", "principal_yaw_rad",
                    "symmetry", "top_height_m", "decomposition", "paths", "inertia_source"):
            assert key in entry, key
        assert set(entry["triangles"]) == {"raw", "render", "collision_hulls"}
        assert len(entry["resting_pose"]["quat_xyzw"]) == 4
        assert entry["decomposition"] == "vhacd"
        for rel in entry["paths"].values():
            assert (root / rel).exists(), rel  # relative to data/ycb


def test_urdf_loads_with_published_mass_and_positive_definite_inertia(converted):
    root, manifest = converted
    cid = _client()
    try:
        for object_id, entry in manifest["objects"].items():
            body = _load(root, entry, cid)
            info = p.getDynamicsInfo(body, -1, physicsClientId=cid)
            assert info[0] == pytest.approx(entry["mass_kg"])
            assert np.allclose(info[3], 0.0, atol=1e-9)  # inertial origin = link origin (the COM)
            assert min(info[2]) > 0
            assert np.all(np.linalg.eigvalsh(np.array(entry["inertia_kgm2"])) > 0)
    finally:
        p.disconnect(cid)


def test_masses_are_the_published_ones_and_sizes_plausible(converted):
    _, manifest = converted
    brick, can = manifest["objects"]["061_foam_brick"], manifest["objects"]["005_tomato_soup_can"]
    assert brick["mass_kg"] == pytest.approx(0.028) and can["mass_kg"] == pytest.approx(0.349)
    # The foam brick is 50 x 75 x 50 mm; the soup can 66 mm wide and 101 mm tall, standing.
    assert sorted(brick["size_m"]) == pytest.approx([0.05, 0.05, 0.075], abs=0.008)
    assert can["size_m"][2] == pytest.approx(0.101, abs=0.006)
    assert can["symmetry"] == "continuous" and brick["symmetry"] == 2


def test_render_mesh_is_within_budget_and_textured(converted):
    root, manifest = converted
    for object_id, entry in manifest["objects"].items():
        visual = root / entry["paths"]["visual"]
        faces = [line for line in visual.read_text().splitlines() if line.startswith("f ")]
        assert 0 < len(faces) == entry["triangles"]["render"] <= PARAMS.render_triangles
        assert entry["render_texture"] == "uv"
        mtl = (visual.parent / "visual.mtl").read_text()
        texture = mtl.split("map_Kd", 1)[1].split()[0]
        with Image.open(visual.parent / texture) as written, Image.open(scan_files(root / "raw", object_id).texture) as scan:
            # The scans' 4096 px textures, area-averaged down to the budget: the same picture, its mean colour kept.
            assert max(scan.size) > PARAMS.render_texture_px
            assert list(written.size) == entry["render_texture_px"] and max(written.size) == PARAMS.render_texture_px
            assert written.size[0] * scan.size[1] == written.size[1] * scan.size[0]
            np.testing.assert_allclose(np.asarray(written, dtype=float).mean(axis=(0, 1)),
                                       np.asarray(scan, dtype=float).mean(axis=(0, 1)), atol=1.0)


def test_collision_obj_holds_the_hulls(converted):
    root, manifest = converted
    for entry in manifest["objects"].values():
        hulls = read_obj_groups(root / entry["paths"]["collision"])
        assert len(hulls) == entry["triangles"]["collision_hulls"] >= 1


def test_object_at_resting_pose_stays_put(converted):
    assert_each_object_stays_at_its_resting_pose(*converted)


def assert_each_object_stays_at_its_resting_pose(root: Path, manifest: dict) -> None:
    cid = _client()
    try:
        plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid), physicsClientId=cid)
        p.changeDynamics(plane, -1, lateralFriction=0.8, physicsClientId=cid)
        for object_id, entry in manifest["objects"].items():
            rest = entry["resting_pose"]
            yaw = 0.7  # any yaw on top of the yaw-free resting pose is as stable
            _, quat = p.multiplyTransforms([0, 0, 0], p.getQuaternionFromEuler([0, 0, yaw]), [0, 0, 0], rest["quat_xyzw"])
            body = _load(root, entry, cid, (0.1, -0.2, rest["com_height_m"]), quat)
            start = np.array(p.getBasePositionAndOrientation(body, physicsClientId=cid)[0])
            for _ in range(240):
                p.stepSimulation(physicsClientId=cid)
            end = np.array(p.getBasePositionAndOrientation(body, physicsClientId=cid)[0])
            assert np.linalg.norm(end - start) < 0.002, object_id
            assert _lowest_hull_point_m(root, entry, body, cid) >= -0.002, object_id
            p.removeBody(body, physicsClientId=cid)
    finally:
        p.disconnect(cid)


def test_soup_can_rests_upright_with_its_top_at_its_height(converted):
    _, manifest = converted
    can = manifest["objects"]["005_tomato_soup_can"]
    assert can["resting_pose"]["candidate"] == "upright"
    assert can["resting_pose"]["com_height_m"] == pytest.approx(0.05, abs=0.006)
    assert can["top_height_m"] == pytest.approx(can["size_m"][2], abs=0.003)


def test_remove_yaw_keeps_tilt_and_drops_twist():
    tilt = p.getQuaternionFromEuler([0.3, -0.2, 0.0])
    _, q = p.multiplyTransforms([0, 0, 0], p.getQuaternionFromEuler([0, 0, 1.1]), [0, 0, 0], tilt)
    out = remove_yaw_xyzw(q)
    assert out[2] == pytest.approx(0.0, abs=1e-12)
    z_axis = lambda quat: np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)[2]
    assert np.allclose(z_axis(out), z_axis(q), atol=1e-9)  # same tilt: the object's up is unchanged


@pytest.mark.slow
def test_coacd_decomposes_an_object_into_hulls_that_rest_on_the_table(tmp_path, extract):
    """``convert.decomposition: coacd``, with its params, end to end on the foam brick (about 20 s): hulls within
    ``coacd_max_hulls``, and the object rests where the drop test put it."""
    pytest.importorskip("coacd")
    extract("061_foam_brick", tmp_path / "raw")
    params = dataclasses.replace(PARAMS, decomposition="coacd", coacd_threshold=0.1, coacd_max_hulls=4)
    manifest = convert_all(tmp_path / "raw", tmp_path / "objects", ("061_foam_brick",), params)
    entry = manifest["objects"]["061_foam_brick"]
    hulls = read_obj_groups(tmp_path / entry["paths"]["collision"])
    assert entry["decomposition"] == "coacd" and 1 <= len(hulls) <= 4
    assert_each_object_stays_at_its_resting_pose(tmp_path, manifest)


def test_the_objects_contact_properties_come_from_the_params(tmp_path, extract):
    """``convert.contact`` (were literals of the code): written into the URDF PyBullet loads and into the manifest."""
    from dqpipe.config import ContactParams

    extract("061_foam_brick", tmp_path / "raw")
    contact = ContactParams(lateral_friction=0.5, rolling_friction=0.001, spinning_friction=0.002, restitution=0.1)
    manifest = convert_all(tmp_path / "raw", tmp_path / "objects", ("061_foam_brick",),
                           dataclasses.replace(PARAMS, contact=contact))
    entry = manifest["objects"]["061_foam_brick"]
    assert entry["contact"] == dataclasses.asdict(contact)
    cid = _client()
    try:
        info = p.getDynamicsInfo(_load(tmp_path, entry, cid), -1, physicsClientId=cid)
        # (mass, lateral friction, ..., restitution, rolling friction, spinning friction, ...)
        assert (info[1], info[5], info[6], info[7]) == pytest.approx((0.5, 0.1, 0.001, 0.002))
    finally:
        p.disconnect(cid)


def test_coacd_without_its_package_is_one_line_naming_the_install(tmp_path, extract, monkeypatch):
    """Regression: a ModuleNotFoundError traceback (coacd is an optional extra, not installed by default)."""
    monkeypatch.setitem(sys.modules, "coacd", None)  # import coacd then raises ImportError
    extract("061_foam_brick", tmp_path / "raw")
    with pytest.raises(AssetError, match=r'pip install -c requirements.lock -e "\.\[coacd\]"') as info:
        convert_all(tmp_path / "raw", tmp_path / "objects", ("061_foam_brick",), dataclasses.replace(PARAMS, decomposition="coacd"))
    assert "\n" not in str(info.value) and not (tmp_path / "objects" / "061_foam_brick").exists()


def test_missing_raw_scan_names_the_fetch_stage(tmp_path):
    with pytest.raises(AssetError, match="dvc repro fetch"):
        convert_all(tmp_path / "raw", tmp_path / "objects", ("061_foam_brick",), PARAMS)
    assert not (tmp_path / "objects").exists()


def test_corrupt_scan_is_a_one_line_asset_error(tmp_path, extract):
    extract("061_foam_brick", tmp_path / "raw")
    obj = tmp_path / "raw" / "061_foam_brick" / "google_16k" / "textured.obj"
    obj.write_text("v 0 0 0\nthis is not an obj\n")
    with pytest.raises(AssetError, match="corrupt") as info:
        convert_all(tmp_path / "raw", tmp_path / "objects", ("061_foam_brick",), PARAMS)
    assert "\n" not in str(info.value)


def test_missing_texture_is_reported(tmp_path, extract):
    extract("061_foam_brick", tmp_path / "raw")
    (tmp_path / "raw" / "061_foam_brick" / "google_16k" / "texture_map.jpg").unlink()
    with pytest.raises(AssetError, match="texture"):
        scan_files(tmp_path / "raw", "061_foam_brick")


def test_folder_is_relocatable(converted, tmp_path):
    root, manifest = converted
    entry = manifest["objects"]["061_foam_brick"]
    moved = tmp_path / "elsewhere"
    shutil.copytree(root / entry["paths"]["folder"], moved)
    cid = _client()
    try:
        body = p.loadURDF(str(moved / "061_foam_brick.urdf"), flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        assert p.getVisualShapeData(body, physicsClientId=cid)[0][4].decode().startswith(str(moved))
    finally:
        p.disconnect(cid)


def test_converting_again_gives_the_same_bytes(converted, tmp_path):
    """Regression: the manifest held each object's conversion time, so converting the same scans twice gave two
    objects.json files, and DVC re-ran every stage after convert (a grid run carried to a new clone, whose
    convert ran again, started pre-training over)."""
    root, manifest = converted
    again = convert_all(root / "raw", tmp_path / "objects", OBJECT_IDS[:1], PARAMS)
    assert again["objects"][OBJECT_IDS[0]] == manifest["objects"][OBJECT_IDS[0]]
    folder = manifest["objects"][OBJECT_IDS[0]]["paths"]["folder"]
    first, second = root / folder, tmp_path / folder
    names = sorted(path.relative_to(first) for path in first.rglob("*") if path.is_file())
    assert names == sorted(path.relative_to(second) for path in second.rglob("*") if path.is_file())
    for name in names:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_a_render_texture_is_area_averaged_to_its_budget_or_copied_within_it(tmp_path, suffix):
    """A texture over ``convert.render_texture_px`` is box-averaged down, its aspect kept (a 1-px checkerboard
    becomes its mean grey: a point sample would keep one colour of it); one within the budget, or a budget of 0,
    is the scan's file byte for byte."""
    checkerboard = ((np.indices((32, 64)).sum(axis=0) % 2) * 255).astype(np.uint8)
    source = tmp_path / f"scan{suffix}"
    Image.fromarray(np.repeat(checkerboard[:, :, None], 3, axis=2)).save(source)
    assert write_render_texture(source, tmp_path / f"small{suffix}", 16) == (16, 8)
    with Image.open(tmp_path / f"small{suffix}") as small:
        assert small.size == (16, 8) and small.format == Image.open(source).format
        np.testing.assert_allclose(np.asarray(small, dtype=float), 127.5, atol=2.0 if suffix == ".png" else 6.0)
    for budget in (64, 100, 0):
        copy = tmp_path / f"copy{budget}{suffix}"
        assert write_render_texture(source, copy, budget) == (64, 32)
        assert copy.read_bytes() == source.read_bytes()


def test_a_palette_or_alpha_texture_is_averaged_in_the_colours_pybullet_shows(tmp_path):
    """PyBullet reads a texture's RGB and drops its alpha. Regression: Pillow resizes a palette image by nearest
    neighbour (a checkerboard came out all black) and an RGBA one premultiplied (transparent black texels vanished,
    leaving white where the renderer shows grey)."""
    checkerboard = ((np.indices((32, 64)).sum(axis=0) % 2) * 255).astype(np.uint8)
    rgb = np.repeat(checkerboard[:, :, None], 3, axis=2)
    Image.fromarray(rgb).convert("P").save(tmp_path / "palette.png")
    rgba = np.concatenate([rgb, np.where(checkerboard[:, :, None] == 0, 0, 255).astype(np.uint8)], axis=2)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "alpha.png")
    for name in ("palette.png", "alpha.png"):
        assert write_render_texture(tmp_path / name, tmp_path / f"small_{name}", 16) == (16, 8)
        with Image.open(tmp_path / f"small_{name}") as small:
            np.testing.assert_allclose(np.asarray(small.convert("RGB"), dtype=float), 127.5, atol=2.0, err_msg=name)


@pytest.mark.parametrize("damage", ["junk", "truncated"])
def test_an_unreadable_texture_is_one_line_naming_the_fix(tmp_path, damage):
    """Regression: Pillow's UnidentifiedImageError or "image file is truncated" traceback ended the convert stage."""
    source = tmp_path / "raw" / "061_foam_brick" / "google_16k" / "texture_map.jpg"
    source.parent.mkdir(parents=True)
    Image.fromarray(np.zeros((64, 64, 3), np.uint8) + 90).save(source, quality=95)
    data = source.read_bytes()
    source.write_bytes(b"not an image at all" if damage == "junk" else data[: len(data) // 2])
    for budget in (16, 0):
        with pytest.raises(AssetError, match=rf"texture {source} is unreadable .*: the scan is corrupt, delete "
                                             rf"{source.parent.parent} and run `dvc repro fetch`$"):
            write_render_texture(source, tmp_path / "out.jpg", budget)
        assert not (tmp_path / "out.jpg").exists()
