"""Is a small Cartesian step a small motion? Random actions from home, with the env's guards and without.

For each step: the distance from the TCP after the step to the goal it commanded (the clipped goal; the
pose it started from when IK refused the step), and the largest joint change the IK commanded. Targets
(issue 10): within 5 mm in >= 99 % of steps, never 5 cm away, no commanded joint step above
``env.max_joint_step_rad``. ``guards_off`` is the same with the joint-step limit and the workspace box
lifted (the env before them).

Run from the repository root after `dvc repro scene`:  python benchmarks/bench_tracking.py [--episodes 60]
Prints one JSON object.
"""

import argparse
import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from dqpipe.cli import exit_status
from dqpipe.env import ReachEnv  # noqa: E402


def measure(episodes: int, seed: int, **overrides) -> dict:
    env = ReachEnv(observation="state", **overrides)
    rng = np.random.default_rng(seed)
    errors, commanded, moved, refused = [], [], [], 0
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        for _ in range(env.cfg.max_steps):
            q_before = env.arm.joint_positions()
            start, _ = env.arm.tcp_pose()
            _, _, _, _, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
            goal = start if info["ik_failed"] else info["goal_position"]
            errors.append(float(np.linalg.norm(info["tcp_position"] - goal)))
            moved.append(float(np.max(np.abs(env.arm.joint_positions() - q_before))))
            if info["ik_failed"]:
                refused += 1
            else:
                commanded.append(float(np.max(np.abs(env.robot.last_joint_command - q_before))))
    env.close()
    errors = np.asarray(errors)
    return {
        "steps": int(errors.size),
        "within_5mm": float(np.mean(errors < 0.005)),
        "median_mm": round(1000 * float(np.median(errors)), 3),
        "p95_mm": round(1000 * float(np.percentile(errors, 95)), 3),
        "max_mm": round(1000 * float(errors.max()), 3),
        "refused_or_ik_failed": refused / errors.size,
        "max_commanded_joint_step_rad": max(commanded),
        "max_joint_motion_in_a_step_rad": max(moved),
        "steps_moving_a_joint_over_0.5_rad": float(np.mean(np.asarray(moved) > 0.5)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    guarded = ReachEnv(observation="state")
    limit = guarded.cfg.max_joint_step_rad
    guarded.close()
    result = {
        "benchmark": "cartesian_step_tracking",
        "episodes": args.episodes,
        "max_joint_step_rad": limit,
        "guards_on": measure(args.episodes, args.seed),
        "guards_off": measure(args.episodes, args.seed, max_joint_step_rad=100.0, workspace_low_xy_m=(-5.0, -5.0),
                              workspace_high_xy_m=(5.0, 5.0), max_tcp_height_m=5.0),
        "targets": {"within_5mm": 0.99, "max_mm": 50.0, "max_commanded_joint_step_rad": limit},
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
