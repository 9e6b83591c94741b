"""The scripted oracle on every object of the training subset: final reach errors per object (JSON).

Proof that the task, the IK and the action scaling allow the precision we aim for (5 mm, 0.05 rad
within the episode budget). Run from the repository root after `dvc repro scene`:
    python benchmarks/oracle_reach.py [--episodes 5]
"""

import argparse
import json

import numpy as np

from dqpipe.cli import exit_status
from dqpipe.config import load_params
from dqpipe.env import ReachEnv
from dqpipe.evaluate import oracle_policy, run_episodes
from dqpipe.task import episode_list


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=5, help="episodes per object")
    args = parser.parse_args()
    params = load_params()
    ids = params.objects.train
    env = ReachEnv(params=params, object_ids=ids)
    specs = episode_list(params.evaluate.episode_seed, args.episodes * len(ids), ids,
                         params.scene.spawn_center_xy_m, params.scene.spawn_half_extent_m)
    rows = run_episodes(env, oracle_policy, specs, grasp=params.evaluate.grasp)
    per_object = {}
    for object_id in ids:
        mine = [r for r in rows if r["object_id"] == object_id]
        per_object[object_id] = {
            "episodes": len(mine),
            "max_linear_error_mm": round(1000 * max(r["linear_error_m"] for r in mine), 3),
            "max_angle_error_rad": round(max(r["angle_error_rad"] for r in mine), 4),
            "mean_steps": float(np.mean([r["length"] for r in mine])),
            "within_5mm_0.05rad": float(np.mean([r["linear_error_m"] < 0.005 and r["angle_error_rad"] < 0.05 for r in mine])),
            "terminations": sorted({r["termination"] for r in mine}),
            "grasp_success_rate": float(np.mean([r["grasp_success"] for r in mine])),
        }
    print(json.dumps({
        "benchmark": "oracle_reach",
        "max_steps": env.cfg.max_steps,
        "per_object": per_object,
        "all_within_5mm_0.05rad": float(np.mean([r["linear_error_m"] < 0.005 and r["angle_error_rad"] < 0.05 for r in rows])),
        "grasp_success_rate": float(np.mean([r["grasp_success"] for r in rows])),
    }, indent=2))
    env.close()


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
