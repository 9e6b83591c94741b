"""Is the grasp target's yaw only defined up to the gripper's half turn? (JSON)

The Robotiq 3F closes two fingers against one, so a grasp turned by π about the approach axis closes along the
same line. If it grasped as well, the target of a footprint without symmetry (a banana, a mug) could take the
nearer of the two yaws. This runs the scripted oracle to the target and to the target turned by π, on the
same episodes of every object whose footprint has no symmetry, and grasps. Run from the repository root after
`dvc repro scene`:
    python benchmarks/grasp_half_turn.py [--episodes 8]
"""

import argparse
import json

import numpy as np
from scipy.spatial.transform import Rotation

from dqpipe.cli import exit_status
from dqpipe.config import load_params
from dqpipe.env import ReachEnv
from dqpipe.evaluate import oracle_policy, run_episodes
from dqpipe.task import episode_list, load_catalogue


def half_turn_oracle(observation, env) -> np.ndarray:
    """The oracle towards the target turned by π about the table normal (the approach axis points down)."""
    unwrapped = env.unwrapped
    quat = (Rotation.from_euler("z", np.pi) * Rotation.from_quat(unwrapped.task.target_quat_xyzw)).as_quat()
    return unwrapped.oracle_action(goal_quat_xyzw=quat)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=8, help="episodes per object")
    args = parser.parse_args()
    params = load_params()
    manifest = "data/ycb/objects.json"
    every = params.objects.all_ids()
    ids = [i for i, info in load_catalogue(manifest, every).items() if info.symmetry == 1]
    env = ReachEnv(params=params, object_ids=ids, observation="state")
    specs = episode_list(params.evaluate.episode_seed + 3, args.episodes * len(ids), ids,
                         params.scene.spawn_center_xy_m, params.scene.spawn_half_extent_m)
    result = {}
    for name, policy in (("target", oracle_policy), ("target_turned_by_pi", half_turn_oracle)):
        rows = run_episodes(env, policy, specs, grasp=params.evaluate.grasp)
        for object_id in ids:
            mine = [r for r in rows if r["object_id"] == object_id]
            result.setdefault(object_id, {})[name] = {
                "episodes": len(mine),
                "grasp_success_rate": float(np.mean([r["grasp_success"] for r in mine])),
                "max_linear_error_mm": round(1000 * max(r["linear_error_m"] for r in mine), 2),
            }
    env.close()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
