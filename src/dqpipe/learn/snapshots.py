"""Posed scenes for the aux head: labelled frames that no episode can be told apart by.

In RL the aux head learns the target from the frames of the replay buffer: a few hundred episodes, each one
object at one spawn pose. It fits their targets' yaw (0.1-0.2 rad on those frames) by recognising the
episode and generalises no yaw (the mean target's error on new episodes; ``benchmarks/RESULTS.md``, "The
aux head in the TCP frame"). A snapshot is one object placement (a fresh episode draw) and a few TCP poses
set directly by IK, no physics: thousands of placements cost what a few hundred episodes do, and a head
trained on them must read the yaw from the images. With ``sac.aux_snapshots`` scenes the aux loss of every
update is computed on a batch of these frames instead of the replay batch (``ImageSAC.aux_snapshots``).

Poses in the robot base frame: positions in metres, quaternions (x, y, z, w), angles in radians.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import torch as th
from scipy.spatial.transform import Rotation

from dqpipe.env import ReachEnv, pose_features
from dqpipe.errors import ConfigError
from dqpipe.learn.buffer import gather_shifted
from dqpipe.learn.policy import IMAGES_KEY
from dqpipe.task import EpisodeSpec


@dataclasses.dataclass(frozen=True)
class SnapshotPoses:
    """How the TCP is posed in a scene (``sac.aux_snapshot_*``).

    Attributes:
        frames_per_scene: TCP poses per object placement.
        yaw_offset_rad: the TCP's yaw is the target's turned by a uniform ±this about the base's vertical.
        position_noise_m: std of the Gaussian noise on the TCP position, per axis.
        tilt_rad: std of a random rotation vector applied on top (per axis).
    """

    frames_per_scene: int
    yaw_offset_rad: float
    position_noise_m: float
    tilt_rad: float

    @classmethod
    def from_sac(cls, sac) -> "SnapshotPoses":
        return cls(sac.aux_snapshot_frames, sac.aux_snapshot_yaw_offset_rad, sac.aux_snapshot_position_noise_m,
                   sac.aux_snapshot_tilt_rad)


@dataclasses.dataclass
class SnapshotSet:
    """Labelled frames: uint8 (N, 6, H, W) images (best a view of channels-last memory, as the replay buffer
    keeps them: the encoder's convolutions want that order), float32 (N, 9) TCP and target pose features
    (:func:`dqpipe.env.pose_features`), int (N,) index of the object in the env's ``object_ids``."""

    images: th.Tensor
    tcp: th.Tensor
    target: th.Tensor
    object_index: np.ndarray

    def __len__(self) -> int:
        return len(self.tcp)

    def save(self, path: Path, key: str) -> None:
        """Write to ``path`` (an uncompressed ``.npz``, written whole or not at all), labelled with ``key``
        (what the frames were drawn from): :meth:`load` gives them back only for the same key."""
        path = Path(path)
        partial = path.with_name(path.name + ".partial")
        with partial.open("wb") as handle:
            np.savez(handle, key=np.asarray(key), images=self.images.permute(0, 2, 3, 1).numpy(),
                     tcp=self.tcp.numpy(), target=self.target.numpy(), object_index=self.object_index)
        os.replace(partial, path)

    @classmethod
    def load(cls, path: Path, key: str) -> "SnapshotSet | None":
        """The set :meth:`save` wrote to ``path`` with ``key``; None if there is none, or it has another key."""
        path = Path(path)
        if not path.exists():
            return None
        with np.load(path) as saved:
            if str(saved["key"]) != key:
                return None
            channels_last = saved["images"]
            return cls(th.from_numpy(channels_last).permute(0, 3, 1, 2), th.from_numpy(saved["tcp"]),
                       th.from_numpy(saved["target"]), saved["object_index"])

    def sample(self, batch_size: int, shift_pad: int) -> dict[str, th.Tensor]:
        """A random batch (torch's RNG) as an observation dict, images DrQ-shifted by up to ``shift_pad`` px
        while gathering them (the replay buffer's :func:`~dqpipe.learn.buffer.gather_shifted`)."""
        index = th.randint(0, len(self), (batch_size,))
        shifts = (th.randint(0, 2 * shift_pad + 1, (2, batch_size)) - shift_pad).numpy() if shift_pad > 0 else None
        images = gather_shifted(self.images.permute(0, 2, 3, 1).numpy(), index.numpy(), shifts)
        return {IMAGES_KEY: th.from_numpy(images).permute(0, 3, 1, 2), "tcp": self.tcp[index],
                "target": self.target[index]}


def collect_snapshots(env: ReachEnv, specs: list[EpisodeSpec], poses: SnapshotPoses,
                      rng: np.random.Generator) -> SnapshotSet:
    """For each spec: place its object (``env.reset``), then set ``poses.frames_per_scene`` TCP poses
    between the target and home (nearer the target more often: the share of the way home is uniform
    squared), turned and tilted as ``poses`` says from the home target, and render each; a frame's label is the
    target in force at its TCP (``env.symmetric_target``). Poses out of the arm's reach are
    skipped. Leaves ``env`` mid-scene: reset it before stepping."""
    images, tcp, target, objects = [], [], [], []
    home = np.asarray(env.cfg.home_tcp_xyz_m, dtype=np.float64)
    floor = env.robot.table_top_base_z_m + env.cfg.min_tcp_height_m
    for spec in sorted(specs, key=lambda spec: spec.object_id):  # one URDF load per object
        env.reset(options={"episode": spec})
        target_position, target_rotation = env.target_position, Rotation.from_quat(env.home_target_quat_xyzw)
        for _ in range(poses.frames_per_scene):
            share_home = rng.uniform() ** 2
            position = target_position + share_home * (home - target_position) + rng.normal(0.0, poses.position_noise_m, 3)
            position[2] = max(position[2], floor)
            yaw = Rotation.from_rotvec([0.0, 0.0, rng.uniform(-poses.yaw_offset_rad, poses.yaw_offset_rad)])
            rotation = Rotation.from_rotvec(rng.normal(0.0, poses.tilt_rad, 3)) * yaw * target_rotation
            q = env.arm.inverse(position, rotation.as_quat(), env.robot.home_q)
            if q is None:
                continue
            env.arm.reset_joints(q)
            tcp_position, tcp_quat = env.robot.tcp_pose()
            images.append(env.robot.images())
            tcp.append(pose_features(tcp_position, tcp_quat))
            target.append(pose_features(target_position, env.task.target_quat_for(tcp_quat)))
            objects.append(env.object_ids.index(spec.object_id))
    if not images:
        raise ConfigError("no snapshot pose was within the arm's reach: check sac.aux_snapshot_* and env.home_tcp_xyz_m")
    channels_last = np.ascontiguousarray(np.stack(images).transpose(0, 2, 3, 1))
    return SnapshotSet(th.from_numpy(channels_last).permute(0, 3, 1, 2), th.as_tensor(np.stack(tcp)),
                       th.as_tensor(np.stack(target)), np.asarray(objects))
