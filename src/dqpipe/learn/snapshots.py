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
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch as th
from scipy.spatial.transform import Rotation

from dqpipe.config import Params
from dqpipe.env import ReachEnv, pose_features
from dqpipe.errors import ConfigError
from dqpipe.learn.buffer import gather_shifted
from dqpipe.learn.policy import IMAGES_KEY
from dqpipe.task import EpisodeSpec
from dqpipe.workers import job_executor, worker_count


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


ScenePoses = tuple[EpisodeSpec, np.ndarray]
"""One scene to render: its episode and its frames' pose draws, float64 (frames, 8): the share of the way home, the
position noise (3, m), the yaw offset (rad) and the tilt rotation vector (3, rad)."""


def draw_scene_poses(specs: Sequence[EpisodeSpec], poses: SnapshotPoses, rng: np.random.Generator) -> list[ScenePoses]:
    """Every scene's pose draws from ``rng``, in rendering order (by object: one URDF load per object), drawn before
    any rendering so that a scene's frames do not depend on which process renders it or what it rendered before."""
    scenes = []
    for spec in sorted(specs, key=lambda spec: spec.object_id):
        draws = np.empty((poses.frames_per_scene, 8))
        for frame in draws:
            frame[0] = rng.uniform() ** 2  # nearer the target more often
            frame[1:4] = rng.normal(0.0, poses.position_noise_m, 3)
            frame[4] = rng.uniform(-poses.yaw_offset_rad, poses.yaw_offset_rad)
            frame[5:8] = rng.normal(0.0, poses.tilt_rad, 3)
        scenes.append((spec, draws))
    return scenes


def render_scenes(env: ReachEnv, scenes: Sequence[ScenePoses]) -> dict[str, np.ndarray]:
    """The frames of ``scenes`` in ``env``: for each, place its object (``env.reset``), set each drawn TCP pose by IK
    (position between the target and home, turned about the base's vertical and tilted from the home target) and
    render it; a frame's label is the target in force at its TCP (``env.symmetric_target``). Poses out of the arm's
    reach are skipped. Returns uint8 ``images`` (N, H, W, 6), channels last; float32 ``tcp`` and ``target`` (N, 9)
    pose features; int ``object_index`` (N,) into ``env.object_ids``. Leaves ``env`` mid-scene: reset it before
    stepping."""
    home = np.asarray(env.cfg.home_tcp_xyz_m, dtype=np.float64)
    floor = env.robot.table_top_base_z_m + env.cfg.min_tcp_height_m
    images, tcp, target, objects = None, [], [], []
    for spec, draws in scenes:
        env.reset(options={"episode": spec})
        target_position, target_rotation = env.target_position, Rotation.from_quat(env.home_target_quat_xyzw)
        for draw in draws:
            share_home, noise, yaw_offset, tilt = draw[0], draw[1:4], draw[4], draw[5:8]
            position = target_position + share_home * (home - target_position) + noise
            position[2] = max(position[2], floor)
            yaw = Rotation.from_rotvec([0.0, 0.0, yaw_offset])
            rotation = Rotation.from_rotvec(tilt) * yaw * target_rotation
            q = env.arm.inverse(position, rotation.as_quat(), env.robot.home_q)
            if q is None:
                continue
            env.arm.reset_joints(q)
            tcp_position, tcp_quat = env.robot.tcp_pose()
            frame = env.robot.images()
            if images is None:  # every frame of the scenes, written once in the encoder's memory order
                images = np.empty((sum(len(d) for _, d in scenes), *frame.shape[1:], frame.shape[0]), np.uint8)
            images[len(tcp)] = frame.transpose(1, 2, 0)
            tcp.append(pose_features(tcp_position, tcp_quat))
            target.append(pose_features(target_position, env.task.target_quat_for(tcp_quat)))
            objects.append(env.object_ids.index(spec.object_id))
    return {"images": images[:len(tcp)] if images is not None else None, "tcp": np.asarray(tcp, np.float32),
            "target": np.asarray(target, np.float32), "object_index": np.asarray(objects, int)}


def _snapshot_set(parts: Sequence[dict[str, np.ndarray]]) -> SnapshotSet:
    parts = [part for part in parts if len(part["tcp"])]
    if not parts:
        raise ConfigError("no snapshot pose was within the arm's reach: check sac.aux_snapshot_* and env.home_tcp_xyz_m")
    joined = {key: parts[0][key] if len(parts) == 1 else np.concatenate([part[key] for part in parts])
              for key in parts[0]}
    return SnapshotSet(th.from_numpy(joined["images"]).permute(0, 3, 1, 2), th.from_numpy(joined["tcp"]),
                       th.from_numpy(joined["target"]), joined["object_index"])


def collect_snapshots(env: ReachEnv, specs: Sequence[EpisodeSpec], poses: SnapshotPoses,
                      rng: np.random.Generator) -> SnapshotSet:
    """For each spec: place its object, then set ``poses.frames_per_scene`` TCP poses between the target and home
    (nearer the target more often: the share of the way home is uniform squared), turned and tilted as ``poses``
    says from the home target, and render each (:func:`render_scenes`), in ``env``, in this process."""
    return _snapshot_set([render_scenes(env, draw_scene_poses(specs, poses, rng))])


@dataclasses.dataclass(frozen=True)
class SnapshotScene:
    """What a process needs to render posed scenes of ``object_ids`` (picklable: a worker builds its env from it)."""

    params: Params
    object_ids: tuple[str, ...]
    scene_dir: Path
    objects_manifest: Path

    def make_env(self) -> ReachEnv:
        return ReachEnv(params=self.params, object_ids=list(self.object_ids), scene_dir=self.scene_dir,
                        objects_manifest=self.objects_manifest)


class SnapshotRenderer:
    """``render_scenes`` of a chunk of scenes in a fresh env of this process."""

    def __init__(self, scene: SnapshotScene) -> None:
        self.scene = scene

    def __call__(self, scenes: Sequence[ScenePoses]) -> dict[str, np.ndarray]:
        env = self.scene.make_env()  # ~0.05 s: the objects load at their first scene
        try:
            return render_scenes(env, scenes)
        finally:
            env.close()


WORKER_PRELOAD = ("dqpipe.learn.snapshots",)
SCENES_PER_CHUNK = 100
"""Scenes rendered in one fresh env. Fixed, so that the frames do not depend on the worker count: PyBullet renders a
scene now and then a pixel apart (by one grey level) after another history of the env (an object moved there
rather than loaded, other objects loaded before), though every pose it reports is the same."""


def collect_snapshots_in_workers(scene: SnapshotScene, specs: Sequence[EpisodeSpec], poses: SnapshotPoses,
                                 rng: np.random.Generator, workers: int, scenes_per_chunk: int = SCENES_PER_CHUNK,
                                 between_chunks: Callable[[], None] = lambda: None) -> SnapshotSet:
    """The posed scenes of :func:`collect_snapshots`, rendered by ``workers`` processes at once (0: one per CPU; 1: in
    this process) in chunks of ``scenes_per_chunk`` consecutive scenes, each chunk in a fresh env. The pose draws
    are all drawn here first, so the set is the same, byte for byte, for any number of workers (not for another
    chunk size). ``between_chunks`` is called before each chunk is handed out and before each result is taken; an
    exception it raises stops the rendering (the chunks not started are dropped)."""
    scenes = draw_scene_poses(specs, poses, rng)
    chunks = [scenes[start:start + scenes_per_chunk] for start in range(0, len(scenes), scenes_per_chunk)]
    with job_executor(SnapshotRenderer(scene), worker_count(workers, len(chunks)), preload=WORKER_PRELOAD) as submit:
        futures = []
        for chunk in chunks:  # with one worker, a submit renders its chunk here and now
            between_chunks()
            futures.append(submit(chunk))
        parts = []
        for future in futures:
            between_chunks()
            parts.append(future.result())
    return _snapshot_set(parts)
