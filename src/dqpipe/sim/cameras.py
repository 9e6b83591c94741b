"""The three simulated Intel RealSense D435i cameras: wrist, front and side.

Each camera renders with PyBullet's CPU renderer (``ER_TINY_RENDERER``: headless, no GPU, shadows
off, no segmentation mask) and gives two channels:

- **grey**: ITU-R BT.601 luma of the colour image, ``Y = 0.299 R + 0.587 G + 0.114 B``.
- **depth**: metric depth along the optical axis (metres, linearised from the z-buffer), clipped to
  ``[depth_near_m, depth_far_m]`` and mapped linearly to [0, 1] (near -> 0, far or empty -> 1).

As uint8 (0-255) a camera gives (2, H, W); :meth:`CameraRig.render_all` stacks
wrist (grey, depth), front (grey, depth), side (grey, depth) into (6, H, W).

Field of view. The D435i's published fields of view (H x V) are 69 x 42 degrees for the colour
sensor and 87 x 58 degrees for the depth sensor; the paper's authors rendered with 80 degrees.
Images here are square, so one angle serves both axes. The default, 42 degrees, is the largest
square that the *colour* sensor covers (its vertical FOV): a centre crop of a real colour frame
with depth aligned to colour, as ``rs2::align`` gives it. Pass ``fov_deg=58`` (square crop of the
depth stream) or ``fov_deg=80`` (the authors' setting) to trade realism for a wider view.

Poses. ``front`` and ``side`` are fixed in the world and look at a point just above the spawn
centre. By default (:func:`default_fixed_camera_poses`) ``front`` stands beyond the spawn region on
the line from the robot base through the spawn centre, facing back towards the robot, and ``side``
stands the same distance off to the side (that line turned by +90 degrees about world z). ``wrist``
follows a robot link each frame, looking along the link's +z axis (the tool flange's approach axis
for UR ``tool0``), with an optional fixed offset. Camera frames follow the optical convention:
+z forward, +x right, +y down in the image.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np
import pybullet as p

from dqpipe.sim.world import World

D435I_COLOR_FOV_DEG = (69.0, 42.0)  # (horizontal, vertical), Intel's D435i datasheet
D435I_DEPTH_FOV_DEG = (87.0, 58.0)
PAPER_AUTHORS_FOV_DEG = 80.0
DEFAULT_FOV_DEG = D435I_COLOR_FOV_DEG[1]
DEFAULT_RESOLUTION = 84
CAMERA_NAMES = ("wrist", "front", "side")
BT601_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


@dataclasses.dataclass(frozen=True)
class FixedCameraPose:
    """A camera fixed in the world: eye and look-at target in the world frame (metres), up vector."""

    eye_world_m: tuple[float, float, float]
    target_world_m: tuple[float, float, float]
    up_world: tuple[float, float, float] = (0.0, 0.0, 1.0)


def default_fixed_camera_poses(
    world: World,
    *,
    distance_m: float = 1.0,
    height_m: float = 0.6,
    target_height_m: float = 0.2,
) -> dict[str, FixedCameraPose]:
    """Front and side camera poses derived from the world's robot base and spawn centre.

    Args:
        world: gives the robot base position, spawn centre and table top height.
        distance_m: horizontal distance from the spawn centre to each camera.
        height_m: camera height above the table top.
        target_height_m: height above the table top of the point both cameras look at
            (above the spawn centre, so an object and the tool approaching it are in view).
    """
    spawn = world.spawn_center_world_m
    away = spawn[:2] - np.asarray(world.robot_base_xyz_m[:2])
    norm = float(np.linalg.norm(away))
    # Spawn centre at the base itself: fall back to the robot base frame's +x.
    base_x_world = world.base_to_world([1.0, 0.0, 0.0]) - world.base_to_world([0.0, 0.0, 0.0])
    away = away / norm if norm > 1e-9 else base_x_world[:2]
    side_dir = np.array([-away[1], away[0]])  # +90 degrees about world z
    top = world.table_top_z_m
    target = (float(spawn[0]), float(spawn[1]), top + target_height_m)

    def eye(direction: np.ndarray) -> tuple[float, float, float]:
        xy = spawn[:2] + distance_m * direction
        return (float(xy[0]), float(xy[1]), top + height_m)

    return {
        "front": FixedCameraPose(eye(away), target),
        "side": FixedCameraPose(eye(side_dir), target),
    }


class CameraRig:
    """The wrist, front and side cameras of one :class:`World`.

    Args:
        world: the world to render.
        robot_id: body carrying the wrist camera.
        wrist_link: link index the wrist camera is mounted on (e.g. ``world.link_index(robot, "tool0")``).
        resolution: square image size, pixels.
        fov_deg: field of view of the square image, degrees (see the module docstring).
        depth_near_m, depth_far_m: depth clipping range; also the renderer's near and far planes.
        front, side: fixed poses; default :func:`default_fixed_camera_poses`.
        wrist_offset_xyz_m, wrist_offset_quat_xyzw: camera pose in the wrist link's frame. With the
            identity the camera sits at the link origin looking along the link's +z, image "up"
            towards the link's -y.
        light_direction: direction towards the light, world frame (fixed so images are stable).
    """

    def __init__(
        self,
        world: World,
        robot_id: int,
        wrist_link: int,
        *,
        resolution: int = DEFAULT_RESOLUTION,
        fov_deg: float = DEFAULT_FOV_DEG,
        depth_near_m: float = 0.05,
        depth_far_m: float = 2.0,
        front: FixedCameraPose | None = None,
        side: FixedCameraPose | None = None,
        wrist_offset_xyz_m: Sequence[float] = (0.0, 0.0, 0.0),
        wrist_offset_quat_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
        light_direction: Sequence[float] = (0.4, -0.6, 1.0),
    ) -> None:
        if resolution <= 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
        if not 0.0 < depth_near_m < depth_far_m:
            raise ValueError(f"need 0 < depth_near_m < depth_far_m, got {depth_near_m}, {depth_far_m}")
        if not 0.0 < fov_deg < 180.0:
            raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
        self.world = world
        self.robot_id = int(robot_id)
        self.wrist_link = int(wrist_link)
        self.resolution = int(resolution)
        self.fov_deg = float(fov_deg)
        self.depth_near_m = float(depth_near_m)
        self.depth_far_m = float(depth_far_m)
        self.wrist_offset_xyz_m = tuple(float(v) for v in wrist_offset_xyz_m)
        self.wrist_offset_quat_xyzw = tuple(float(v) for v in wrist_offset_quat_xyzw)
        self.light_direction = [float(v) for v in light_direction]

        defaults = default_fixed_camera_poses(world) if front is None or side is None else {}
        self.fixed_poses: dict[str, FixedCameraPose] = {
            "front": front or defaults["front"],
            "side": side or defaults["side"],
        }
        cid = world.client_id
        # Computed once: intrinsics and fixed cameras never change.
        self.projection_matrix = p.computeProjectionMatrixFOV(
            fov=self.fov_deg, aspect=1.0, nearVal=self.depth_near_m, farVal=self.depth_far_m, physicsClientId=cid
        )
        self._fixed_view = {
            name: p.computeViewMatrix(list(pose.eye_world_m), list(pose.target_world_m), list(pose.up_world), physicsClientId=cid)
            for name, pose in self.fixed_poses.items()
        }

    @classmethod
    def from_scene(cls, world: World, scene, robot_id: int, wrist_link: int, **kwargs) -> "CameraRig":
        """Build from :class:`dqpipe.config.SceneParams` (resolution, field of view, depth range); ``kwargs`` as the
        constructor."""
        kwargs.setdefault("resolution", scene.camera_resolution)
        kwargs.setdefault("fov_deg", scene.camera_fov_deg)
        kwargs.setdefault("depth_near_m", scene.depth_near_m)
        kwargs.setdefault("depth_far_m", scene.depth_far_m)
        return cls(world, robot_id, wrist_link, **kwargs)

    # ------------------------------------------------------------------ poses
    def wrist_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the wrist camera's optical frame now: (position m, quat xyzw)."""
        link_pos, link_quat = self.world.link_pose(self.robot_id, self.wrist_link)
        pos, quat = p.multiplyTransforms(
            link_pos, link_quat, self.wrist_offset_xyz_m, self.wrist_offset_quat_xyzw
        )
        return np.array(pos), np.array(quat)

    def view_matrix(self, name: str) -> tuple[float, ...]:
        """PyBullet view matrix (16 floats, column-major) of a camera now."""
        if name == "wrist":
            pos, quat = self.wrist_pose()
            rot = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
            forward, down = rot[:, 2], rot[:, 1]
            return p.computeViewMatrix(
                list(pos), list(pos + forward), list(-down), physicsClientId=self.world.client_id
            )
        try:
            return self._fixed_view[name]
        except KeyError:
            raise KeyError(f"no camera {name!r}: use one of {', '.join(CAMERA_NAMES)}") from None

    # ------------------------------------------------------------------ images
    def render_float(self, name: str) -> np.ndarray:
        """One camera as float32 (2, H, W) in [0, 1]: grey, normalised depth."""
        grey, depth_m = self._render_raw(name)
        depth = (depth_m - self.depth_near_m) / (self.depth_far_m - self.depth_near_m)
        return np.stack([grey / 255.0, depth]).astype(np.float32)

    def render(self, name: str) -> np.ndarray:
        """One camera as uint8 (2, H, W): grey 0-255, depth near 0 .. far 255."""
        grey, depth_m = self._render_raw(name)
        depth = (depth_m - self.depth_near_m) * (255.0 / (self.depth_far_m - self.depth_near_m))
        out = np.empty((2, self.resolution, self.resolution), dtype=np.uint8)
        np.rint(grey, out=grey)
        out[0] = grey
        out[1] = np.rint(depth)
        return out

    def render_all(self) -> np.ndarray:
        """All cameras as uint8 (6, H, W): wrist grey, wrist depth, front grey, front depth, side grey, side depth."""
        return np.concatenate([self.render(name) for name in CAMERA_NAMES])

    def render_all_float(self) -> np.ndarray:
        """As :meth:`render_all`, float32 in [0, 1] (for previews)."""
        return np.concatenate([self.render_float(name) for name in CAMERA_NAMES])

    def render_rgb(self, name: str, resolution: int | None = None) -> np.ndarray:
        """One camera in colour, uint8 (H, W, 3), at ``resolution`` (default the rig's): the same view and
        field of view as the observation, for videos and previews (the agent never sees colour)."""
        size = int(resolution or self.resolution)
        rgba, _ = self._camera_image(name, size)
        return np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[..., :3].copy()

    def depth_m(self, name: str) -> np.ndarray:
        """Metric depth (H, W) along the optical axis, metres, clipped to the depth range."""
        return self._render_raw(name)[1]

    def _render_raw(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Grey luma float32 (H, W) in 0-255 and metric depth float32 (H, W) in metres."""
        size = self.resolution
        rgba, zbuffer = self._camera_image(name, size)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[..., :3]
        grey = rgb.astype(np.float32) @ BT601_LUMA
        depth_m = linearise_depth(np.asarray(zbuffer, dtype=np.float32).reshape(size, size), self.depth_near_m, self.depth_far_m)
        return grey, depth_m

    def _camera_image(self, name: str, size: int):
        """PyBullet's (rgba, z-buffer) of one camera at ``size`` × ``size`` pixels (TinyRenderer, no shadows)."""
        _, _, rgba, zbuffer, _ = p.getCameraImage(
            size,
            size,
            viewMatrix=self.view_matrix(name),
            projectionMatrix=self.projection_matrix,
            shadow=0,
            lightDirection=self.light_direction,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.world.client_id,
        )
        return rgba, zbuffer


def linearise_depth(zbuffer: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """OpenGL z-buffer values in [0, 1] -> metric depth along the optical axis, clipped to [near, far]."""
    depth = (far_m * near_m) / (far_m - (far_m - near_m) * zbuffer)
    return np.clip(depth, near_m, far_m).astype(np.float32, copy=False)


def focal_length_px(resolution: int, fov_deg: float) -> float:
    """Pinhole focal length in pixels of a square image with this field of view."""
    return resolution / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
