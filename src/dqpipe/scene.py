"""The ``scene`` stage: assemble the robot, then check the whole scene before writing it.

Checks, each a hard failure (AssetError) when it does not hold:
  - the simulated arm's flange pose agrees with the UR5e DH model (``dqpipe.kinematics``)
    to ``fk_tolerance_m`` and ``fk_tolerance_rad`` at random joint angles (PyBullet's own
    rounding leaves ~1e-7 m and ~1e-6 rad);
  - every object, placed at its recorded resting pose in the spawn region, stays put on the
    table (moves less than ``rest_tolerance_m`` and tilts less than ``rest_tolerance_rad``);
  - each camera's images have the configured shape and use the [0, 255] range.
Outputs: ``out_dir`` (robot.urdf, robot.json, meshes/, scene.json) and ``previews_dir``
(the whole scene and each camera's greyscale and depth images, as the paper's Fig. 1).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pybullet

from dqpipe import kinematics
from dqpipe.assets.robot import build_robot_urdf
from dqpipe.config import Params
from dqpipe.env import ReachEnv
from dqpipe.errors import AssetError
from dqpipe.io import atomic_dir, write_bytes_atomic, write_json_atomic
from dqpipe.sim.arm import pose_matrix
from dqpipe.task import EpisodeSpec, tilt_rad

CAMERAS = ("wrist", "front", "side")


def fk_errors(env: ReachEnv, rng: np.random.Generator, samples: int) -> tuple[float, float]:
    """Largest (position m, orientation rad) gap between the simulated flange and the DH model's,
    over random joint angles."""
    flange = env.world.link_index(env.robot.body, "tool0")
    world_from_base = pose_matrix(*env.world.pose_base_to_world(np.zeros(3), [0, 0, 0, 1]))
    worst_m, worst_rad = 0.0, 0.0
    for _ in range(samples):
        q = rng.uniform(-math.pi, math.pi, 6)
        env.arm.reset_joints(q)
        simulated = pose_matrix(*env.world.link_pose(env.robot.body, flange))
        model = world_from_base @ kinematics.URDF_BASE_LINK_FROM_DH_BASE @ kinematics.forward(q)
        position, angle = kinematics.pose_error(simulated, model)
        worst_m, worst_rad = max(worst_m, float(position)), max(worst_rad, float(angle))
    return worst_m, worst_rad


def rest_check(env: ReachEnv, object_id: str, seconds: float) -> dict:
    """Place ``object_id`` at the spawn centre, simulate ``seconds``, and measure how it moved."""
    env.reset(options={"episode": EpisodeSpec(object_id, tuple(env.scene.spawn_center_xy_m), 0.0)})
    env.task.release_object()  # with its real mass: a static object would always "rest"
    start, _ = env.object_pose()
    env.world.step(int(round(seconds / env.world.time_step_s)))
    end, quat = env.object_pose()
    return {
        "moved_m": float(np.linalg.norm(end - start)),
        "tilt_rad": tilt_rad(env.catalogue[object_id], quat),
        "height_above_table_m": float(end[2] - env.robot.table_top_base_z_m),
    }


def _to_png(image: np.ndarray) -> bytes:
    ok, encoded = cv2.imencode(".png", image)
    assert ok
    return encoded.tobytes()


def overview_image(env: ReachEnv, width: int = 640, height: int = 480) -> np.ndarray:
    """An oblique RGB view of the whole scene (uint8 BGR for OpenCV)."""
    target = env.world.spawn_center_world_m
    target = [float(target[0]) * 0.5, float(target[1]) * 0.5, env.scene.table_top_z_m + 0.2]
    view = pybullet.computeViewMatrixFromYawPitchRoll(target, 1.6, 45.0, -30.0, 0.0, 2, physicsClientId=env.world.client_id)
    projection = pybullet.computeProjectionMatrixFOV(50.0, width / height, 0.05, 5.0, physicsClientId=env.world.client_id)
    _, _, rgba, _, _ = pybullet.getCameraImage(
        width, height, view, projection, renderer=pybullet.ER_TINY_RENDERER, physicsClientId=env.world.client_id
    )
    rgb = np.reshape(np.asarray(rgba, dtype=np.uint8), (height, width, 4))[:, :, :3]
    return np.ascontiguousarray(rgb[:, :, ::-1])


def write_previews(env: ReachEnv, previews_dir: Path, scale: int = 4) -> list[str]:
    """The scene overview and every camera's grey and depth image (upscaled ×``scale``, nearest)."""
    names = []
    write_bytes_atomic(previews_dir / "scene.png", _to_png(overview_image(env)))
    names.append("scene.png")
    images = env.robot.images()
    for index, camera in enumerate(CAMERAS):
        for channel, kind in enumerate(("grey", "depth")):
            image = images[2 * index + channel]
            big = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
            name = f"{camera}_{kind}.png"
            write_bytes_atomic(previews_dir / name, _to_png(big))
            names.append(name)
    return names


def build_scene(
    params: Params,
    robotiq_root: Path,
    objects_manifest: Path,
    out_dir: Path,
    previews_dir: Path,
    *,
    fk_samples: int = 50,
    fk_tolerance_m: float = 1e-6,
    fk_tolerance_rad: float = 1e-5,
    rest_seconds: float = 1.0,
    rest_tolerance_m: float = 0.005,
    rest_tolerance_rad: float = 0.05,
) -> dict:
    """Build and check the scene; write ``out_dir`` and ``previews_dir`` only if every check passes."""
    object_ids = params.assets.object_ids()
    with atomic_dir(out_dir) as staging, atomic_dir(previews_dir) as previews:
        build_robot_urdf(robotiq_root, staging / "robot", light_meshes=params.scene.light_meshes)
        for item in (staging / "robot").iterdir():
            item.rename(staging / item.name)
        (staging / "robot").rmdir()
        env = ReachEnv(params=params, scene_dir=staging, objects_manifest=objects_manifest, object_ids=object_ids)
        try:
            rng = np.random.default_rng(params.seed)
            fk_error, fk_angle = fk_errors(env, rng, fk_samples)
            if fk_error > fk_tolerance_m or fk_angle > fk_tolerance_rad:
                raise AssetError(
                    f"simulated UR5e differs from its DH model by {fk_error:.3g} m / {fk_angle:.3g} rad: "
                    "rebuild robot.urdf (dvc repro scene --force)"
                )
            resting = {object_id: rest_check(env, object_id, rest_seconds) for object_id in object_ids}
            for object_id, check in resting.items():
                if check["moved_m"] > rest_tolerance_m or check["tilt_rad"] > rest_tolerance_rad:
                    raise AssetError(
                        f"{object_id} does not rest on the table (moved {check['moved_m'] * 1000:.1f} mm, tilted {check['tilt_rad']:.3f} rad): "
                        "re-run `dvc repro convert --force` with a longer convert.drop_seconds"
                    )
            # The camera check on the first prepared object: the scene depends on no choice among them.
            observation, _ = env.reset(options={"episode": EpisodeSpec(object_ids[0], tuple(params.scene.spawn_center_xy_m), 0.0)})
            images = observation["images"]
            resolution = params.scene.camera_resolution
            if images.shape != (6, resolution, resolution) or images.dtype != np.uint8:
                raise AssetError(f"camera images have shape {images.shape}, expected (6, {resolution}, {resolution})")
            channel_ranges = [[int(c.min()), int(c.max())] for c in images]
            if any(high == low for low, high in channel_ranges):
                raise AssetError(f"a camera image is blank (channel min/max {channel_ranges}): check the camera poses in the scene params")
            preview_names = write_previews(env, previews)
        finally:
            env.close()
        manifest = {
            "robot_urdf": "robot.urdf",
            "fk_max_error_m": fk_error,
            "fk_max_error_rad": fk_angle,
            "fk_samples": fk_samples,
            "resting": resting,
            "camera_resolution": resolution,
            "camera_channel_ranges": channel_ranges,
            "previews": preview_names,
            "home_q_rad": [float(a) for a in env.robot.home_q],
        }
        write_json_atomic(staging / "scene.json", manifest)
    return manifest
