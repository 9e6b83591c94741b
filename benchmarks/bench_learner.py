"""Gradient updates/s and replay memory: SB3's default image SAC vs dqpipe's ImageSAC, side by side.

Full dqpipe observation: 6×84×84 uint8 images + 9-D ``tcp`` (+ 9-D privileged ``target``, seen by our
asymmetric critic only; SB3's ``MultiInputPolicy`` gets images + tcp), 6-D actions, batch 256, replay
buffers filled with random data, CPU. Variants are timed in interleaved rounds (one update of each per
round: ours, SB3, ours, SB3, ...) so that load from other processes hits them alike; medians over the
timed rounds, for every thread count asked for. Prints one JSON object.

    .venv/bin/python benchmarks/bench_learner.py [--threads 2 1] [--rounds 12] [--warmup 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.logger import Logger

from dqpipe.cli import exit_status
from dqpipe.config import load_params
from dqpipe.learn.agent import make_agent
from dqpipe.learn.buffer import uint8_to_bf16_bits

VECTOR_DIM = 9  # tcp and target: position (3) + a 6-D rotation


class RandomImageEnv(gym.Env):
    """Only the spaces matter: the buffers are filled directly."""

    def __init__(self, image_shape: tuple[int, int, int], seed: int, with_target: bool):
        keys = {
            "images": spaces.Box(0, 255, image_shape, np.uint8),
            "tcp": spaces.Box(-np.inf, np.inf, (VECTOR_DIM,), np.float32),
        }
        if with_target:
            keys["target"] = spaces.Box(-np.inf, np.inf, (VECTOR_DIM,), np.float32)
        self.observation_space = spaces.Dict(keys)
        self.action_space = spaces.Box(-1.0, 1.0, (6,), np.float32)
        self.observation_space.seed(seed)

    def reset(self, *, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def _obs_bytes(env: gym.Env) -> int:
    return sum(int(np.prod(s.shape)) * s.dtype.itemsize for s in env.observation_space.spaces.values())


def _fill_random(arrays: dict[str, np.ndarray], rng: np.random.Generator) -> None:
    for arr in arrays.values():
        if arr.dtype == np.uint8:
            arr[...] = rng.integers(0, 256, arr.shape, dtype=np.uint8)
        elif arr.dtype == np.uint16:  # images stored as bf16 bits (CompactDictReplayBuffer's bf16_images)
            arr[...] = uint8_to_bf16_bits(rng.integers(0, 256, arr.shape, dtype=np.uint8))
        else:
            arr[...] = rng.normal(size=arr.shape).astype(arr.dtype)


def _buffer_bytes(buf) -> int:
    if hasattr(buf, "nbytes") and callable(buf.nbytes):
        return buf.nbytes()
    arrays = [*buf.observations.values(), *buf.next_observations.values(), buf.actions, buf.rewards, buf.dones,
              buf.timeouts]
    return int(sum(a.nbytes for a in arrays))


def build_sb3(env: gym.Env, buffer_size: int, batch_size: int, rng: np.random.Generator) -> SAC:
    model = SAC("MultiInputPolicy", env, buffer_size=buffer_size, batch_size=batch_size, learning_starts=0,
                device="cpu", seed=0)
    buf = model.replay_buffer
    _fill_random(buf.observations, rng)
    _fill_random(buf.next_observations, rng)
    buf.actions[...] = rng.uniform(-1, 1, buf.actions.shape)
    buf.full = True
    return model


def build_ours(env: gym.Env, buffer_size: int, batch_size: int, rng: np.random.Generator, **options) -> SAC:
    """params.yaml's ``sac`` with the benchmark's sizes; ``options``: SacParams fields or make_agent's layout."""
    layout = {k: options.pop(k) for k in ("encoder_strides", "encoder_kernel_sizes", "buffer_bf16_images") if k in options}
    sac = dataclasses.replace(load_params().sac, batch_size=batch_size, buffer_size=buffer_size, learning_starts=0,
                              train_freq=1, device="cpu", **options)
    model = make_agent(env, sac, 0, **layout)
    buf = model.replay_buffer
    _fill_random(buf.observations, rng)
    buf.actions[...] = rng.uniform(-1, 1, buf.actions.shape)
    buf.has_transition[:-1] = True
    buf.full = True
    return model


# params.yaml's sac is "ours"; the others are ablations of one choice each.
VARIANTS = {
    "ours": {},
    "ours_aux_encoder": dict(encoder="aux"),
    "sb3_default": None,
    "ours_fp32": dict(precision="fp32"),
    "ours_uint8_buffer": dict(buffer_bf16_images=False),
    "ours_no_augment": dict(augment=False),
    "ours_prev_encoder_3x3_s2211": dict(encoder_strides=(2, 2, 1, 1), encoder_kernel_sizes=(3, 3, 3, 3)),
    "ours_keypoints_48": dict(encoder="aux_only", aux_frame="tcp", encoder_pool="keypoints", encoder_channels=48),
    "ours_keypoints_24": dict(encoder="aux_only", aux_frame="tcp", encoder_pool="keypoints", encoder_channels=24),
    "ours_aux_only_tcp": dict(encoder="aux_only", aux_frame="tcp"),  # the learning profile's flatten encoder
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--buffer-size", type=int, default=1000)
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS))
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    image_shape = (6, args.image_size, args.image_size)
    ours_env = RandomImageEnv(image_shape, seed=0, with_target=True)
    sb3_env = RandomImageEnv(image_shape, seed=0, with_target=False)

    models = {}
    for name in args.variants:
        options = VARIANTS[name]
        model = (build_sb3(sb3_env, args.buffer_size, args.batch_size, rng) if options is None
                 else build_ours(ours_env, args.buffer_size, args.batch_size, rng, **options))
        model.set_logger(Logger(folder=None, output_formats=[]))
        models[name] = model

    per_threads = {}
    for threads in args.threads:
        th.set_num_threads(threads)
        times: dict[str, list[float]] = {name: [] for name in models}
        for round_index in range(args.warmup + args.rounds):
            for name, model in models.items():
                start = time.perf_counter()
                model.train(gradient_steps=1, batch_size=args.batch_size)
                if round_index >= args.warmup:
                    times[name].append(time.perf_counter() - start)
        median_ms = {name: 1000 * statistics.median(ts) for name, ts in times.items()}
        entry = {
            "median_ms_per_update": {k: round(v, 1) for k, v in median_ms.items()},
            "updates_per_s": {k: round(1000 / v, 2) for k, v in median_ms.items()},
            "load_average_1min": round(os.getloadavg()[0], 2),
        }
        if "sb3_default" in median_ms:
            entry["speedup_vs_sb3"] = {
                k: round(median_ms["sb3_default"] / v, 2) for k, v in median_ms.items() if k != "sb3_default"
            }
        per_threads[str(threads)] = entry

    obs_bytes = {"ours": _obs_bytes(ours_env), "sb3": _obs_bytes(sb3_env)}
    replay = {}
    for name, model in models.items():
        if name in ("ours", "sb3_default"):
            per_transition = _buffer_bytes(model.replay_buffer) / model.replay_buffer.buffer_size
            own_obs = obs_bytes["sb3" if name == "sb3_default" else "ours"]
            replay[name] = {"bytes_per_transition": round(per_transition, 1),
                            "ratio_to_one_observation": round(per_transition / own_obs, 4)}
    result = {
        "batch_size": args.batch_size,
        "observation": {"ours": {"images": list(image_shape), "tcp": VECTOR_DIM, "target": VECTOR_DIM},
                        "sb3_default": {"images": list(image_shape), "tcp": VECTOR_DIM}},
        "bytes_per_observation": obs_bytes,
        "timed_updates_per_variant": args.rounds,
        "by_torch_threads": per_threads,
        "replay": replay,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
