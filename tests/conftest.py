"""Shared fixtures: the offline asset mirror, and a small real scene built from it once per session."""

import dataclasses
import os
from pathlib import Path
from types import SimpleNamespace

import pytest
from hypothesis import settings

# No per-example deadline: under `-n auto` on 2 cores an example's time is the machine's load, not the code's, and a
# deadline turned that into "Unreliable test timings" failures. Speed belongs in benchmarks/.
settings.register_profile("dqpipe", deadline=None)
settings.load_profile("dqpipe")

ROOT = Path(__file__).resolve().parents[1]
SCENE_OBJECTS = ("061_foam_brick", "005_tomato_soup_can")


def find_asset_mirror() -> Path | None:
    """$DQPIPE_ASSET_MIRROR, else ``shared/assets`` beside the checkout (as CI lays it out)."""
    candidate = Path(os.environ.get("DQPIPE_ASSET_MIRROR", ROOT.parent / "shared" / "assets"))
    return candidate if (candidate / "ycb" / "google").is_dir() else None


@pytest.fixture(scope="session")
def asset_mirror() -> Path:
    mirror = find_asset_mirror()
    if mirror is None:
        message = "offline asset mirror not found: put shared/assets beside the checkout or set DQPIPE_ASSET_MIRROR"
        if os.environ.get("CI"):
            pytest.fail(message)  # CI always has the mirror: a skip there would hide the scene tests
        pytest.skip(message)
    return mirror


@pytest.fixture(scope="session")
def base_params():
    from dqpipe.config import load_params

    return load_params(ROOT / "params.yaml")


@pytest.fixture(scope="session")
def scene_assets(asset_mirror, base_params, tmp_path_factory):
    """Fetched, converted and assembled assets for two small objects, as the stages would write them."""
    from dqpipe.assets.fetch import fetch_all
    from dqpipe.assets.robot import build_robot_urdf
    from dqpipe.assets.ycb import convert_all, write_manifest

    root = tmp_path_factory.mktemp("scene_assets")
    assets = dataclasses.replace(
        base_params.assets,
        ycb_base_url=(asset_mirror / "ycb").as_uri(),
        robotiq_base_url=(asset_mirror / "robotiq").as_uri(),
    )
    fetch_all(assets, SCENE_OBJECTS, root / "ycb" / "raw", root / "robotiq" / "raw", progress=None)
    convert = dataclasses.replace(base_params.convert, vhacd_resolution=20000, drop_seconds=0.5)
    manifest = convert_all(root / "ycb" / "raw", root / "ycb" / "objects", SCENE_OBJECTS, convert)
    write_manifest(root / "ycb" / "objects.json", manifest)
    build_robot_urdf(root / "robotiq" / "raw", root / "scene", light_meshes=True)
    return SimpleNamespace(
        root=root,
        robotiq_root=root / "robotiq" / "raw",
        objects_manifest=root / "ycb" / "objects.json",
        scene_dir=root / "scene",
        object_ids=SCENE_OBJECTS,
    )


@pytest.fixture(scope="session")
def small_params(base_params):
    """The repository params with small images, for fast env tests."""
    scene = dataclasses.replace(base_params.scene, camera_resolution=32)
    objects = dataclasses.replace(base_params.objects, pretrain=SCENE_OBJECTS[:1], train=SCENE_OBJECTS, held_out=())
    assets = dataclasses.replace(base_params.assets, objects=SCENE_OBJECTS)  # what scene_assets prepared
    return dataclasses.replace(base_params, scene=scene, objects=objects, assets=assets)


@pytest.fixture(scope="session")
def short_episode_params(small_params):
    """``small_params`` with 4-step episodes and a tiny SAC, for tests that run saved agents in the scene."""
    return dataclasses.replace(small_params, env=dataclasses.replace(small_params.env, max_steps=4),
                               sac=dataclasses.replace(small_params.sac, batch_size=8, buffer_size=100, torch_threads=1))


def pytest_collection_modifyitems(items):
    """The slow tests first (in file order): pytest-xdist then starts them at once on both workers, instead of
    leaving one worker to finish a long test alone at the end."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
