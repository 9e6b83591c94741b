"""Posed scenes for the aux head (sac.aux_snapshots): real frames of the real scene, and their use in training."""

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dqpipe.env import ReachEnv, pose_features
from dqpipe.errors import ConfigError
from dqpipe.learn.snapshots import SnapshotPoses, collect_snapshots
from dqpipe.task import episode_list


def _rotation(features: np.ndarray) -> Rotation:
    x, y = features[3:6], features[6:9]
    return Rotation.from_matrix(np.stack([x, y, np.cross(x, y)], axis=1))


def test_each_scene_is_its_object_placement_with_tcp_poses_about_its_target(small_params, scene_assets):
    env = ReachEnv(params=small_params, object_ids=scene_assets.object_ids, scene_dir=scene_assets.scene_dir,
                   objects_manifest=scene_assets.objects_manifest, privileged=True)
    center, half = small_params.scene.spawn_center_xy_m, small_params.scene.spawn_half_extent_m
    specs = episode_list(7, 4, scene_assets.object_ids, center, half)
    poses = SnapshotPoses(frames_per_scene=3, yaw_offset_rad=1.0, position_noise_m=0.01, tilt_rad=0.05)
    snapshots = collect_snapshots(env, specs, poses, np.random.default_rng(0))

    assert 10 <= len(snapshots) <= 12 and snapshots.images.shape[1:] == (6, 32, 32)
    targets = {}
    for spec in specs:  # the targets the env gives each placement: the labels
        env.reset(options={"episode": spec})
        targets.setdefault(spec.object_id, []).append(pose_features(env.target_position, env.target_quat_xyzw))
    home = np.asarray(small_params.env.home_tcp_xyz_m)
    yaws = []
    for i in range(len(snapshots)):
        tcp, target = snapshots.tcp[i].numpy(), snapshots.target[i].numpy()
        object_id = scene_assets.object_ids[snapshots.object_index[i]]
        assert any(np.allclose(target, t, atol=1e-6) for t in targets[object_id])
        # Between the target and home, within the noise (4 std, per axis).
        along = np.clip(np.dot(tcp[:3] - target[:3], home - target[:3]) / np.sum((home - target[:3]) ** 2), 0, 1)
        assert np.linalg.norm(tcp[:3] - (target[:3] + along * (home - target[:3]))) < 0.07
        relative = (_rotation(target).inv() * _rotation(tcp)).as_rotvec()
        yaws.append(relative[2])
        assert np.linalg.norm(relative) < 1.0 + 4 * 0.05 * np.sqrt(3)
    assert np.ptp(yaws) > 0.8  # the yaw offsets spread: the gripper's yaw does not give the target's away
    grey = snapshots.images[:, 0].float()
    assert (grey[0] - grey[-1]).abs().mean() > 1.0  # a new view each frame


def test_with_the_nearest_symmetric_target_each_frame_is_labelled_with_the_grasp_nearest_its_tcp(
        small_params, scene_assets):
    """``env.symmetric_target: nearest``: a posed frame's label is the equivalent grasp nearest that frame's TCP,
    the target the reward would measure to there; turned by up to ±3 rad, some frames of a two-fold object are
    labelled with the half-turned grasp."""
    from dqpipe.task import equivalent_angle_error

    env = ReachEnv(params=small_params, object_ids=["061_foam_brick"], scene_dir=scene_assets.scene_dir,
                   objects_manifest=scene_assets.objects_manifest, privileged=True, symmetric_target="nearest")
    spec = episode_list(7, 1, ["061_foam_brick"], small_params.scene.spawn_center_xy_m,
                        small_params.scene.spawn_half_extent_m)[0]
    poses = SnapshotPoses(frames_per_scene=12, yaw_offset_rad=3.0, position_noise_m=0.01, tilt_rad=0.05)
    snapshots = collect_snapshots(env, [spec], poses, np.random.default_rng(0))
    env.reset(options={"episode": spec})
    home_target = env.home_target_quat_xyzw.copy()
    turned = 0
    for i in range(len(snapshots)):
        tcp, label = _rotation(snapshots.tcp[i].numpy()), _rotation(snapshots.target[i].numpy())
        # The label is the object's grasp or its half-turned equivalent, at the equivalent angle from the TCP.
        from_home = (Rotation.from_quat(home_target).inv() * label).magnitude()
        assert min(from_home, abs(np.pi - from_home)) == pytest.approx(0.0, abs=1e-4)
        assert (tcp.inv() * label).magnitude() == pytest.approx(equivalent_angle_error(tcp.as_quat(), home_target, 2), abs=1e-4)
        turned += from_home > np.pi / 2
    assert 0 < turned < len(snapshots)
    env.close()


def test_posed_scenes_are_the_same_bytes_for_any_number_of_worker_processes(small_params, scene_assets):
    """The pose draws are drawn before any rendering and each chunk of scenes renders in a fresh env, so 2 workers
    (chunks at once, in processes of their own) give the set of 1 (the chunks one after the other, here), in the
    scenes' order: the frames, labels and object indices, byte for byte."""
    from dqpipe.learn import snapshots

    ids = scene_assets.object_ids
    specs = episode_list(11, 7, ids, small_params.scene.spawn_center_xy_m, small_params.scene.spawn_half_extent_m)
    poses = SnapshotPoses(frames_per_scene=2, yaw_offset_rad=1.0, position_noise_m=0.01, tilt_rad=0.05)
    scene = snapshots.SnapshotScene(small_params, tuple(ids), scene_assets.scene_dir, scene_assets.objects_manifest)
    one, two = (snapshots.collect_snapshots_in_workers(scene, specs, poses, np.random.default_rng(4), workers,
                                                       scenes_per_chunk=2)  # 4 chunks, shared between the workers
                for workers in (1, 2))
    assert len(one) == len(two) >= 12 and set(one.object_index) == {0, 1}
    for field in ("images", "tcp", "target"):
        assert torch.equal(getattr(two, field), getattr(one, field)), field
    assert np.array_equal(two.object_index, one.object_index)
    rendered = [ids[i] for i in one.object_index]
    assert rendered == sorted(rendered)  # by object id, as the draws are
    assert two.images.is_contiguous(memory_format=torch.channels_last)  # the encoder's memory order
    # The first chunk is what one env gives for its scenes.
    env = ReachEnv(params=small_params, object_ids=ids, scene_dir=scene_assets.scene_dir,
                   objects_manifest=scene_assets.objects_manifest)
    first = snapshots.render_scenes(env, snapshots.draw_scene_poses(specs, poses, np.random.default_rng(4))[:2])
    env.close()
    assert np.array_equal(first["images"], one.images[:len(first["tcp"])].permute(0, 2, 3, 1).numpy())


def test_snapshots_need_an_aux_head(base_params):
    from dqpipe.config import params_from_dict

    data = dataclasses.asdict(base_params)
    data["sac"].update(aux_snapshots=100, encoder="critic")
    with pytest.raises(ConfigError, match="sac.aux_snapshots=100 .* set sac.encoder to aux or aux_only"):
        params_from_dict(data)


def test_saved_snapshots_come_back_whole_and_only_for_their_key(tmp_path):
    import torch

    from dqpipe.learn.snapshots import SnapshotSet

    rng = np.random.default_rng(3)
    channels_last = rng.integers(0, 256, (5, 8, 8, 6), dtype=np.uint8)
    original = SnapshotSet(torch.from_numpy(channels_last).permute(0, 3, 1, 2),
                           torch.as_tensor(rng.normal(size=(5, 9)).astype(np.float32)),
                           torch.as_tensor(rng.normal(size=(5, 9)).astype(np.float32)), np.arange(5) % 2)
    path = tmp_path / "snapshots.npz"
    original.save(path, "run-a")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["snapshots.npz"]  # no partial file left
    loaded = SnapshotSet.load(path, "run-a")
    for field in ("images", "tcp", "target"):
        assert torch.equal(getattr(loaded, field), getattr(original, field)), field
    assert loaded.images.permute(0, 2, 3, 1).is_contiguous()  # channels-last memory, as the sampler wants
    assert np.array_equal(loaded.object_index, original.object_index)
    assert SnapshotSet.load(path, "run-b") is None and SnapshotSet.load(tmp_path / "none.npz", "run-a") is None
