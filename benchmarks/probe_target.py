"""Can the image encoder see where the target is? A supervised bound on the aux head (issue 10; JSON).

The learning configuration's aux head estimates the grasp target from the image features. In RL its loss
competes with the critic's and its data come from the agent's own visits. This trains the same encoder and
head (``SharedEncoderSACPolicy.aux_loss``: the target pose about its running mean, the known TCP pose
subtracted), with the same Adam step and DrQ shifts, by plain regression on frames of noisy-oracle episodes
of the training objects: no RL, no critic. On frames of other episodes it then measures the estimated
target's position error (mm) and rotation error (rad), beside the mean-target predictor (a head that
ignores the images: the blind level), by episode phase (the first frame at home; the last ten, near the
target) and per object.

If this bound sits near the blind level, the encoder cannot see the yaw at this resolution and no RL change
will make it; if far below, the signal is lost in the RL training. Run from the repository root after
`dvc repro scene` (one torch thread; collection ≈ 50 ms per frame, an update ≈ 60 ms):
    python benchmarks/probe_target.py [--episodes 150] [--test-episodes 40] [--updates 3000]
    python benchmarks/probe_target.py --cameras wrist      # zero the other cameras' channels
    python benchmarks/probe_target.py --aux-frame tcp      # the head estimates the target in the TCP's frame
    python benchmarks/probe_target.py --yaw-offset 1.57    # the gripper's yaw decorrelated from the target's
    python benchmarks/probe_target.py --encoder-pool keypoints --encoder-channels 48   # per-camera soft keypoints
    python benchmarks/probe_target.py --frames-cache /tmp/probe.npz ...   # collect once, compare encoders on it
    python benchmarks/probe_target.py --set scene.camera_resolution=128    # any param, params.yaml untouched
    python benchmarks/probe_target.py --snapshots 6000 --yaw-offset 1.57   # posed scenes, not episodes
    python benchmarks/probe_target.py --model runs/NAME/models/finetune/best_model.zip   # a trained agent's head
    python benchmarks/probe_target.py --model M --rollouts agent --replay-buffer runs/NAME/models/finetune/checkpoint/replay_buffer.pkl
    python benchmarks/probe_target.py --input-center --frames-cache /tmp/probe.npz ...   # pixels centred on 0

``encoder_test_by_target_jump`` splits the held-out yaw error near the target's end by whether the object lies
within ``dqpipe.task.NEAR_TARGET_JUMP_RAD`` (0.1 rad) of a yaw where the task's target jumps by 2π/n
(``benchmarks/target_switch.py`` for the agents), beside the angle to the nearest equivalent grasp: where those two differ, the head learned a grasp the symmetry
makes as good, not the task's.

``encoder_filters`` counts the dead and dormant filters of each conv layer on the held-out frames
(``dqpipe.learn.dormant``), after training and (``_at_init``) before it. ``--input-center`` gives the first conv
x / 255 - 0.5 instead of x / 255 (folded into its bias): an experiment here only, the library's encoder is unchanged.

With ``--model`` nothing is trained: the agent's own aux head (``sac.encoder`` aux or aux_only) is measured on
the same held-out frames, beside the mean target, so the RL-trained estimate can be set against the bound.
With ``--rollouts agent`` those frames come from the agent's own deterministic episodes instead, and the TCP's
error on them (``tcp_test``) shows whether the agent ends short of a target its head has located (control)
or where its head puts the target (perception).
"""

import argparse
import dataclasses
import io
import json
import time
from pathlib import Path

import numpy as np
import pybullet
import torch as th
from gymnasium import spaces

from dqpipe.cli import exit_status
from dqpipe.env import ReachEnv
from dqpipe.learn.dormant import conv_activity
from dqpipe.learn.encoder import POOLS, InputScaledConv2d
from dqpipe.learn.policy import (
    AUX_FRAMES,
    ERROR_POSITION_SCALE,
    IMAGES_KEY,
    SharedEncoderSACPolicy,
    random_shift,
)
from dqpipe.learn.snapshots import SnapshotPoses, collect_snapshots
from dqpipe.io import write_bytes_atomic
from dqpipe.profile import params_with
from dqpipe.sim.cameras import CAMERA_NAMES
from dqpipe.task import (
    CONTINUOUS,
    NEAR_TARGET_JUMP_RAD,
    equivalent_angle_error,
    episode_list,
    target_switch_margin,
    tcp_yaw,
)


class CenteredInputConv2d(InputScaledConv2d):
    """The first conv on ``input_scale · x - 0.5``: pixels centred on 0, so a filter's response no longer rides on
    the images' mean brightness (unpadded convs: the offset folds exactly into the bias)."""

    def forward(self, x: th.Tensor) -> th.Tensor:
        bias = self.bias - 0.5 * self.weight.sum(dim=(1, 2, 3))
        return th.nn.functional.conv2d(x, self.weight * self.input_scale, bias, self.stride, self.padding,
                                       self.dilation, self.groups)


PHASES = {"first_frame": lambda t, n: t == 0, "last_10_frames": lambda t, n: t >= n - 10, "all_frames": lambda t, n: True}


def collect(env: ReachEnv, specs, noise: float, rng: np.random.Generator, agent=None,
            yaw_offset_rad: float = 0.0) -> dict[str, np.ndarray]:
    """Every frame of noisy-oracle episodes (or, given ``agent``, of its own deterministic episodes): images,
    TCP and target features, step index, object index. With ``yaw_offset_rad`` the oracle of each episode
    aims at the target turned about the vertical by its own offset, uniform in ±``yaw_offset_rad``: the
    gripper's yaw then no longer gives the target's away."""
    frames: dict[str, list] = {"images": [], "tcp": [], "target": [], "step": [], "object": []}
    for spec in specs:
        observation, _ = env.reset(options={"episode": spec})
        offset = pybullet.getQuaternionFromEuler([0.0, 0.0, rng.uniform(-yaw_offset_rad, yaw_offset_rad)])
        goal_quat = pybullet.multiplyTransforms([0, 0, 0], offset, [0, 0, 0], env.target_quat_xyzw)[1]
        for t in range(env.cfg.max_steps):
            frames["images"].append(observation["images"])
            frames["tcp"].append(observation["tcp"])
            frames["target"].append(observation["target"])
            frames["step"].append(t)
            frames["object"].append(env.object_ids.index(spec.object_id))
            if agent is not None:
                action = agent.predict(observation, deterministic=True)[0]
            else:
                action = env.oracle_action(goal_quat_xyzw=np.asarray(goal_quat)) + rng.normal(0.0, noise, env.action_space.shape)
            observation, *_ = env.step(np.clip(action, -1.0, 1.0).astype(np.float32))
    return {k: np.stack(v) for k, v in frames.items()}


def rotation_from_features(features: np.ndarray) -> np.ndarray:
    """(N, 9) pose features (position, first two rotation columns) → (N, 3, 3) rotations (Gram–Schmidt)."""
    a, b = features[:, 3:6], features[:, 6:9]
    x = a / np.linalg.norm(a, axis=1, keepdims=True)
    y = b - np.sum(x * b, axis=1, keepdims=True) * x
    y = y / np.linalg.norm(y, axis=1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], axis=2)


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame position error (m) and rotation angle (rad) between (N, 9) pose features."""
    linear = np.linalg.norm(estimate[:, :3] - truth[:, :3], axis=1)
    relative = np.einsum("nji,njk->nik", rotation_from_features(estimate), rotation_from_features(truth))
    angle = np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    return linear, angle


def estimate_targets(policy: SharedEncoderSACPolicy, data: dict[str, np.ndarray], batch: int = 512) -> np.ndarray:
    """(N, 9) estimated target pose features (metres, rotation columns) from the images and the TCP."""
    out = []
    policy.set_training_mode(False)
    with th.no_grad():
        for start in range(0, len(data["tcp"]), batch):
            obs = {k: th.as_tensor(data[k][start:start + batch]) for k in (IMAGES_KEY, "tcp", "target")}
            features = policy.encode(obs[IMAGES_KEY])
            scaled = policy.aux_estimate(features, obs) + policy.scaled_pose(obs["tcp"])
            out.append(scaled.numpy())
    estimate = np.concatenate(out).astype(np.float64)
    estimate[:, :3] /= ERROR_POSITION_SCALE  # decimetres back to metres
    return estimate


def summary(estimate: np.ndarray, data: dict[str, np.ndarray], max_steps: int, object_ids) -> dict:
    """Mean error (mm / rad) of ``estimate`` against the true target, by episode phase and per object."""
    linear, angle = pose_errors(estimate, data["target"].astype(np.float64))
    result = {}
    for phase, keep in PHASES.items():
        mask = np.array([keep(t, max_steps) for t in data["step"]])
        if not mask.any():
            continue  # snapshots have no first or last frames
        result[phase] = {"linear_error_mm": round(1000 * float(np.mean(linear[mask])), 1),
                         "angle_error_rad": round(float(np.mean(angle[mask])), 3)}
    last = np.array([PHASES["last_10_frames"](t, max_steps) for t in data["step"]])
    result["per_object_last_10_frames"] = {
        object_id: {"linear_error_mm": round(1000 * float(np.mean(linear[last & (data["object"] == i)])), 1),
                    "angle_error_rad": round(float(np.mean(angle[last & (data["object"] == i)])), 3)}
        for i, object_id in enumerate(object_ids) if np.any(last & (data["object"] == i))
    }
    return result


DISTANCE_BINS_M = ((0.0, 0.05), (0.05, 0.15), (0.15, np.inf))


def by_target_jump(estimate: np.ndarray, data: dict[str, np.ndarray], symmetries: list[int],
                   reference_yaw_rad: float, max_steps: int) -> dict:
    """Mean angle error (rad) of ``estimate`` on the last ten frames of each episode, split by whether the
    object's yaw is within :data:`dqpipe.task.NEAR_TARGET_JUMP_RAD` of one where the task's target jumps by 2π/n
    (``dqpipe.task.target_switch_margin``; objects with one grasp yaw or a round footprint apart), beside the angle
    to the nearest equivalent grasp (``dqpipe.task.equivalent_angle_error``), which no jump changes."""
    from scipy.spatial.transform import Rotation

    _, angle = pose_errors(estimate, data["target"].astype(np.float64))
    target_quats = Rotation.from_matrix(rotation_from_features(data["target"].astype(np.float64))).as_quat()
    estimate_quats = Rotation.from_matrix(rotation_from_features(estimate)).as_quat()
    symmetry = np.array([symmetries[i] for i in data["object"]])
    margin = np.array([target_switch_margin(q, n, reference_yaw_rad) for q, n in zip(target_quats, symmetry)])
    equivalent = np.array([equivalent_angle_error(e, q, n) for e, q, n in zip(estimate_quats, target_quats, symmetry)])
    last = np.array([PHASES["last_10_frames"](t, max_steps) for t in data["step"]])
    near = margin < NEAR_TARGET_JUMP_RAD  # NaN (no jump) counts as neither
    groups = {"near_a_jump": last & near, "far_from_a_jump": last & (margin >= NEAR_TARGET_JUMP_RAD),
              "one_grasp_yaw": last & (symmetry == 1), "round_footprint": last & (symmetry == CONTINUOUS)}
    return {name: {"frames": int(mask.sum()), "angle_error_rad": round(float(np.mean(angle[mask])), 3),
                   "angle_error_equivalent_rad": round(float(np.mean(equivalent[mask])), 3)}
            for name, mask in groups.items() if mask.any()}


def replay_buffer_frames(path: str, count: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A random sample of ``count`` stored observations of a run's replay buffer (the frames its head was
    trained on), as (N, C, H, W) images and (N, 9) TCP and target features."""
    import pickle

    with open(path, "rb") as file:
        buffer = pickle.load(file)
    stored = buffer.buffer_size if buffer.full else buffer.pos
    index = np.sort(rng.choice(stored, min(count, stored), replace=False))
    observations = buffer.observations
    return {
        IMAGES_KEY: np.ascontiguousarray(np.asarray(observations[IMAGES_KEY][index]).transpose(0, 3, 1, 2)),  # stored NHWC
        "tcp": np.asarray(observations["tcp"][index]).reshape(len(index), -1),
        "target": np.asarray(observations["target"][index]).reshape(len(index), -1),
    }


def by_distance(estimate: np.ndarray, data: dict[str, np.ndarray]) -> dict:
    """Mean error (mm / rad) of ``estimate`` and of the TCP itself, by the TCP's distance to the target."""
    linear, angle = pose_errors(estimate, data["target"].astype(np.float64))
    tcp_linear, tcp_angle = pose_errors(data["tcp"].astype(np.float64), data["target"].astype(np.float64))
    result = {}
    for low, high in DISTANCE_BINS_M:
        mask = (tcp_linear >= low) & (tcp_linear < high)
        if mask.any():
            result[f"tcp_{low:.2f}_to_{high:.2f}_m"] = {
                "frames": int(mask.sum()),
                "linear_error_mm": round(1000 * float(np.mean(linear[mask])), 1),
                "angle_error_rad": round(float(np.mean(angle[mask])), 3),
                "tcp_linear_error_mm": round(1000 * float(np.mean(tcp_linear[mask])), 1),
                "tcp_angle_error_rad": round(float(np.mean(tcp_angle[mask])), 3)}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=150, help="training episodes (all frames kept)")
    parser.add_argument("--snapshots", type=int, default=0, metavar="SCENES",
                        help="train on posed scenes (dqpipe.learn.snapshots) instead of episodes: this many object "
                             "placements, --snapshot-frames TCP poses each (yaw offset: --yaw-offset, default "
                             "the params' sac.aux_snapshot_yaw_offset_rad)")
    parser.add_argument("--snapshot-frames", type=int, default=4)
    parser.add_argument("--test-episodes", type=int, default=40, help="held-out episodes of the same objects")
    parser.add_argument("--updates", type=int, default=3000)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--noise", type=float, default=0.1, help="std of the oracle's action noise (the warm-up's)")
    parser.add_argument("--cameras", nargs="+", default=list(CAMERA_NAMES), choices=CAMERA_NAMES,
                        help="cameras the encoder sees; the others' channels are zeroed")
    parser.add_argument("--features-dim", type=int, default=None, help="default: params.yaml's sac.features_dim")
    parser.add_argument("--encoder-pool", choices=POOLS, default=None,
                        help="the encoder's pool (dqpipe.learn.encoder); default: params.yaml's sac.encoder_pool")
    parser.add_argument("--encoder-channels", type=int, default=None,
                        help="conv filters, all cameras together; default: params.yaml's sac.encoder_channels")
    parser.add_argument("--frames-cache", metavar="NPZ",
                        help="load the oracle frames from this file if it was written with the same collection "
                             "options, else collect them and write it")
    parser.add_argument("--aux-frame", choices=AUX_FRAMES, default=None,
                        help="the frame the head estimates the target in; default: params.yaml's sac.aux_frame")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--set", dest="assignments", nargs="*", default=[], metavar="KEY=VALUE",
                        help="params overrides, e.g. scene.camera_resolution=128 (as `python -m dqpipe.profile --set`)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--model", help="a trained agent (best_model.zip) whose aux head to measure instead")
    parser.add_argument("--replay-buffer", metavar="PKL",
                        help="with --model: also measure its head on 3 000 frames of this replay buffer (its "
                             "checkpoint's replay_buffer.pkl: the frames it trained on), by TCP distance")
    parser.add_argument("--yaw-offset", type=float, default=0.0, metavar="RAD",
                        help="each oracle episode aims at the target turned by a yaw offset uniform in ±RAD")
    parser.add_argument("--rollouts", choices=("oracle", "agent"), default="oracle",
                        help="whose episodes give the held-out frames: the noisy oracle's or (with --model) the "
                             "agent's own; the TCP's own error on them is reported beside the head's")
    parser.add_argument("--input-center", action="store_true",
                        help="the first conv sees x / 255 - 0.5 (this probe only; see the module docstring)")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    if (args.rollouts == "agent" or args.replay_buffer) and not args.model:
        parser.error("--rollouts agent and --replay-buffer need --model")
    if args.input_center and args.model:
        parser.error("--input-center trains a new encoder: it does not go with --model")
    th.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    params = params_with(args.params, args.assignments)
    ids = params.objects.train
    env = ReachEnv(params=params, object_ids=ids, privileged=True)
    env.reset(seed=args.seed)
    center, half = params.scene.spawn_center_xy_m, params.scene.spawn_half_extent_m
    # Episode seeds apart from evaluate.episode_seed's list and from each other.
    started = time.perf_counter()
    agent = None
    if args.model:
        from dqpipe.learn.agent import ImageSAC

        agent = ImageSAC.load(args.model, device="cpu")
        if agent.policy.aux_head is None:
            raise SystemExit(f"{args.model} has no aux head (sac.encoder critic or state): nothing to measure")
        args.episodes = 0  # only the mean target is fitted: on the same training frames' seed, fewer of them
    # The frames depend on the params too (resolution, cameras, substeps): the whole params go in the key.
    collection = json.dumps([args.episodes, args.snapshots, args.snapshot_frames, args.test_episodes, args.noise, args.seed, args.yaw_offset,
                             dataclasses.asdict(params)], sort_keys=True, default=str)
    cached = None
    if args.frames_cache and agent is None and Path(args.frames_cache).exists():
        with np.load(args.frames_cache) as file:
            if str(file["collection"]) == collection:
                cached = {split: {k[len(split) + 1:]: file[k] for k in file.files if k.startswith(split + "/")}
                          for split in ("train", "test")}
    if cached is not None:
        train, test = cached["train"], cached["test"]
    else:
        if args.snapshots:
            poses = SnapshotPoses(args.snapshot_frames, args.yaw_offset or params.sac.aux_snapshot_yaw_offset_rad,
                                  params.sac.aux_snapshot_position_noise_m, params.sac.aux_snapshot_tilt_rad)
            snapshots = collect_snapshots(env, episode_list(args.seed * 1000 + 13, args.snapshots, ids, center, half),
                                          poses, rng)
            train = {"images": snapshots.images.numpy(), "tcp": snapshots.tcp.numpy(),
                     "target": snapshots.target.numpy(), "object": snapshots.object_index,
                     "step": np.full(len(snapshots), -1)}  # no episode phase
        else:
            train = collect(env, episode_list(args.seed * 1000 + 11, max(args.episodes, 50), ids, center, half),
                            args.noise, rng, yaw_offset_rad=args.yaw_offset)
        # Their own noise stream: the held-out frames stay the same whatever the training frames are.
        test = collect(env, episode_list(args.seed * 1000 + 12, args.test_episodes, ids, center, half), args.noise,
                       np.random.default_rng([args.seed, 12]),
                       agent=agent if args.rollouts == "agent" else None, yaw_offset_rad=args.yaw_offset)
        if args.frames_cache and agent is None:
            # Written whole: a kill mid-write would leave a cache the next run reads as frames.
            buffer = io.BytesIO()
            np.savez(buffer, collection=np.array(collection),
                     **{f"{split}/{k}": v for split, data in (("train", train), ("test", test)) for k, v in data.items()})
            write_bytes_atomic(args.frames_cache, buffer.getvalue())
    collect_s = time.perf_counter() - started
    max_steps = env.cfg.max_steps
    symmetries = [env.catalogue[object_id].symmetry for object_id in ids]
    reference_yaw_rad = tcp_yaw(env.robot.home_quat_xyzw)
    env.close()
    hidden = [i for i, name in enumerate(CAMERA_NAMES) if name not in args.cameras]
    for data in (train, test):
        for i in hidden:
            data["images"][:, 2 * i:2 * i + 2] = 0

    observation_space = spaces.Dict({
        IMAGES_KEY: spaces.Box(0, 255, train["images"].shape[1:], np.uint8),
        "tcp": spaces.Box(-np.inf, np.inf, (9,), np.float32),
        "target": spaces.Box(-np.inf, np.inf, (9,), np.float32),
    })
    if agent is not None:
        policy = agent.policy
        args.updates = 0
    else:
        policy = SharedEncoderSACPolicy(
            observation_space, spaces.Box(-1.0, 1.0, (6,), np.float32), lambda _: params.sac.learning_rate,
            features_dim=args.features_dim or params.sac.features_dim, aux_target=True,
            aux_frame=args.aux_frame or params.sac.aux_frame,
            encoder_channels=args.encoder_channels or params.sac.encoder_channels,
            encoder_pool=args.encoder_pool or params.sac.encoder_pool,
            encoder_image_groups=len(CAMERA_NAMES),
        )
    if args.input_center:
        first = policy.encoder.convs[0]
        assert type(first) is InputScaledConv2d and first.padding == (0, 0)
        first.__class__ = CenteredInputConv2d  # same parameters, so the optimizer built above still holds them
    test_images = th.as_tensor(test["images"])
    filters_at_init = conv_activity(policy.encoder, test_images)
    images = th.as_tensor(train["images"])
    tcp, target = th.as_tensor(train["tcp"]), th.as_tensor(train["target"])
    optimizer = policy.critic.optimizer  # encoder + aux head (the Q heads get no gradient here)
    started, losses = time.perf_counter(), []
    policy.set_training_mode(True)
    for update in range(args.updates):
        index = th.randint(0, len(tcp), (args.batch_size,))
        obs = {IMAGES_KEY: random_shift(images[index], 4), "tcp": tcp[index], "target": target[index]}
        loss = policy.aux_loss(policy.encode(obs[IMAGES_KEY]), obs)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    train_s = time.perf_counter() - started

    blind = np.tile(train["target"].astype(np.float64).mean(0), (len(test["tcp"]), 1))
    test_estimate = estimate_targets(policy, test)  # one encoder pass over the held-out frames, for every summary
    extra = {}
    if args.replay_buffer:
        stored = replay_buffer_frames(args.replay_buffer, 3000, rng)
        extra["replay_buffer_by_distance"] = by_distance(estimate_targets(policy, stored), stored)
        extra["test_by_distance"] = by_distance(test_estimate, test)
    print(json.dumps({
        "frames": {"train": len(train["tcp"]), "test": len(test["tcp"])},
        "cameras": args.cameras,
        "model": args.model,
        "rollouts": args.rollouts,
        "yaw_offset_rad": args.yaw_offset,
        "aux_frame": policy.aux_frame,
        "encoder": {"pool": policy.encoder_pool, "channels": policy.encoder_channels, "input_center": args.input_center},
        "encoder_filters": [f.line() for f in conv_activity(policy.encoder, test_images)],
        "encoder_filters_at_init": [f.line() for f in filters_at_init],
        "updates": args.updates,
        "aux_loss_median": {f"updates_{i}_{i + 500}": round(float(np.median(losses[i:i + 500])), 4)
                            for i in range(0, args.updates, 500)},
        "encoder_test": summary(test_estimate, test, max_steps, ids),
        "encoder_test_by_target_jump": by_target_jump(test_estimate, test, symmetries, reference_yaw_rad, max_steps),
        "encoder_train": summary(estimate_targets(policy, train), train, max_steps, ids)["all_frames"],
        "mean_target_test": summary(blind, test, max_steps, ids),
        "tcp_test": summary(test["tcp"].astype(np.float64), test, max_steps, ids),  # where the tool itself was
        **extra,
        "seconds": {"collect": round(collect_s), "train": round(train_s)},
    }, indent=2))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
