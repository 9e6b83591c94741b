"""Grasp success of the blind baseline and the oracle on the evaluate stage's fixed episodes (JSON).

The evaluate stage's own lists (``evaluate.episodes`` per split, ``evaluate.episode_seed``) of the training and the
held-out objects; each episode reaches with the policy, then runs the grasp task (``evaluate.grasp``: close until
contact, lift home, nothing falls). Beside each success rate its Wilson 95 % interval, and the objects that
left the table (``grasp_lift_m`` below ``--drop-m``: they land on the ground, ``scene.ground_z_m``), and the reaches
that touched the object (``object_contacts``) with the grasp successes after them.
No agent and no reward: the figures measure the scene, the gripper and the grasp check. Run from the repository
root after `dvc repro scene` (one process, about 4 s an episode on a 2-core machine):
    python benchmarks/grasp_baselines.py [--episodes N] [--set KEY=VALUE ...] [--out FILE]
"""

import argparse
import time
from pathlib import Path

from dqpipe.cli import add_scene_options, check_output_file, exit_status, print_json
from dqpipe.env import ReachEnv
from dqpipe.evaluate import blind_fixed_pose, evaluation_episodes, fixed_pose_policy, oracle_policy, run_episodes
from dqpipe.profile import params_with
from dqpipe.report.statistics import wilson_interval

ROOT = Path(__file__).resolve().parents[1]


def grasp_summary(rows: list[dict], drop_m: float) -> dict:
    successes = sum(bool(row["grasp_success"]) for row in rows)
    low, high = wilson_interval(successes / len(rows), len(rows))
    # The reaches that touched the object (under reach_object: static it did not give way), and the grasps after them.
    touched = [row for row in rows if row["object_contacts"] > 0]
    return {"episodes": len(rows), "grasp_success": successes / len(rows), "wilson95": [round(low, 3), round(high, 3)],
            "off_the_table": sum(row["grasp_lift_m"] < -drop_m for row in rows),
            "reach_touched_object": len(touched),
            "grasp_successes_after_a_touch": sum(bool(row["grasp_success"]) for row in touched),
            "successes": [int(bool(row["grasp_success"])) for row in rows]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=None, help="the first N of each list (default: all)")
    parser.add_argument("--drop-m", type=float, default=0.5, help="an object this far below its start left the table (m)")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    add_scene_options(parser, ROOT, "evaluate.grasp.min_fingers=3")
    args = parser.parse_args()
    check_output_file(args.out)
    params = params_with(args.params, args.assignments)
    scene = {"scene_dir": args.scene_dir, "objects_manifest": args.objects_manifest}
    started = time.perf_counter()
    position, quat = blind_fixed_pose(params, **scene)
    policies = {"blind": fixed_pose_policy(position, quat), "oracle": oracle_policy}
    result = {"benchmark": "grasp_baselines", "episode_seed": params.evaluate.episode_seed,
              "assignments": args.assignments, "splits": {}}
    for split, objects in (("train", params.objects.train), ("held_out", params.objects.held_out)):
        if not objects:
            continue
        specs = evaluation_episodes(params, objects)[:args.episodes]
        env = ReachEnv(object_ids=objects, params=params, observation="state", **scene)
        try:
            result["splits"][split] = {name: grasp_summary(run_episodes(env, policy, specs, grasp=params.evaluate.grasp),
                                                           args.drop_m)
                                       for name, policy in policies.items()}
        finally:
            env.close()
    result["wall_s"] = round(time.perf_counter() - started, 1)
    print_json(result, args.out)


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
