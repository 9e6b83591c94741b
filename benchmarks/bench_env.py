"""Env steps per second with random actions, and the split of a step into physics, IK and rendering.

Run from the repository root after `dvc repro scene`:  python benchmarks/bench_env.py [--steps 200]
Prints one JSON object. Medians over the measured steps (and the resets between episodes, each in a new world);
one process, one core.
"""

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from dqpipe.cli import exit_status
from dqpipe.env import ReachEnv  # noqa: E402


class Timed:
    """Wraps a bound method and records the wall time of each call in ``seconds``."""

    def __init__(self, function, seconds: list[float]):
        self.function, self.seconds = function, seconds

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self.function(*args, **kwargs)
        finally:
            self.seconds.append(time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--resolution", type=int, default=None, help="camera resolution (default: params.yaml)")
    args = parser.parse_args()
    env = ReachEnv(camera_resolution=args.resolution)
    split: dict[str, list[float]] = {"physics": [], "ik": [], "render_3_cameras": []}

    def reset(**kwargs) -> None:  # an episode after a stepped one gets a new world: time the new one's parts
        env.reset(**kwargs)
        env.world.step = Timed(env.world.step, split["physics"])
        env.arm.inverse = Timed(env.arm.inverse, split["ik"])
        env.robot.cameras.render_all = Timed(env.robot.cameras.render_all, split["render_3_cameras"])

    rng = np.random.default_rng(0)
    reset(seed=0)
    for seconds in split.values():
        seconds.clear()
    step_seconds, cpu_seconds, reset_seconds = [], [], []
    for _ in range(args.steps):
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        wall, cpu = time.perf_counter(), time.process_time()
        _, _, terminated, truncated, _ = env.step(action)
        step_seconds.append(time.perf_counter() - wall)
        cpu_seconds.append(time.process_time() - cpu)
        if terminated or truncated:
            wall = time.perf_counter()
            reset()
            reset_seconds.append(time.perf_counter() - wall)
    ms = lambda seconds: round(1000 * statistics.median(seconds), 3)  # noqa: E731
    step_ms = ms(step_seconds)
    print(json.dumps({
        "benchmark": "env_step",
        "resolution": env.scene.camera_resolution,
        "cameras": 3,
        "physics_substeps": env.cfg.physics_substeps,
        "steps_measured": args.steps,
        "median_step_ms": step_ms,
        "median_step_cpu_ms": ms(cpu_seconds),
        "steps_per_second": round(1000 / step_ms, 1),
        "split_ms": {name: ms(seconds) for name, seconds in split.items()},
        "resets_measured": len(reset_seconds),
        "median_reset_ms": ms(reset_seconds) if reset_seconds else None,
        "target_steps_per_second": 30,
    }, indent=2))
    env.close()


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
