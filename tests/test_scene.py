"""The scene stage's checks and outputs, on the small real scene."""

import json

import cv2
import pytest

from dqpipe.errors import AssetError
from dqpipe.scene import build_scene


def test_scene_is_built_checked_and_previewed(scene_assets, small_params, tmp_path):
    out, previews = tmp_path / "scene", tmp_path / "previews"
    manifest = build_scene(
        small_params, scene_assets.robotiq_root, scene_assets.objects_manifest, out, previews, fk_samples=20
    )
    assert manifest["fk_max_error_m"] < 1e-6 and manifest["fk_max_error_rad"] < 1e-5
    assert set(manifest["resting"]) == set(scene_assets.object_ids)
    assert all(check["moved_m"] < 0.005 for check in manifest["resting"].values())
    assert json.loads((out / "scene.json").read_text()) == manifest
    assert (out / "robot.urdf").exists() and (out / "robot.json").exists()
    for name in ("scene.png", "wrist_grey.png", "wrist_depth.png", "front_grey.png", "front_depth.png", "side_grey.png", "side_depth.png"):
        image = cv2.imread(str(previews / name))
        assert image is not None and image.size > 0, name


def test_object_that_does_not_rest_fails_and_writes_nothing(scene_assets, small_params, tmp_path):
    manifest = json.loads(scene_assets.objects_manifest.read_text())
    bad = manifest["objects"]["005_tomato_soup_can"]
    bad["resting_pose"]["quat_xyzw"] = [0.0, 0.3826834, 0.0, 0.9238795]  # tilted 45°: it will topple
    broken = tmp_path / "ycb" / "objects.json"
    broken.parent.mkdir()
    for entry in manifest["objects"].values():  # keep paths valid from the new location
        entry["paths"]["urdf"] = str(scene_assets.objects_manifest.parent / entry["paths"]["urdf"])
    broken.write_text(json.dumps(manifest))
    with pytest.raises(AssetError, match="005_tomato_soup_can does not rest on the table"):
        build_scene(small_params, scene_assets.robotiq_root, broken, tmp_path / "scene", tmp_path / "previews", fk_samples=2)
    assert not (tmp_path / "scene").exists() and not (tmp_path / "previews").exists()
