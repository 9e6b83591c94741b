"""Where the task's grasp target jumps: the agents' angle error near the jump and elsewhere (JSON).

For a footprint with n-fold symmetry (a box: 2, the cube: 4) the task's target takes the equivalent yaw nearest
the TCP's yaw at reset, so it jumps by 2π/n where two are equally near. The agent, a continuous function of
its images, cannot jump with it there. This reads finished runs' evaluation episodes (``eval_episodes.csv``:
the agent, training objects), finds each episode's switch margin (``dqpipe.task.target_switch_margin``, radians
the object would have to turn for the target to jump) by placing its object in the real scene, and splits the
agent's angle error and grasp success by whether the margin is under ``--near``. Evaluations since 2026-12-18
record the margin themselves (``target_switch_margin_rad``); this finds it for older ones too. Run from the
repository root after ``dvc repro scene``:
    python benchmarks/target_switch.py results/paper-budget/runs/*/ [--near RAD]
"""

import argparse
import json
import math
from pathlib import Path

import numpy as np

from dqpipe.cli import exit_status
from dqpipe.config import load_params
from dqpipe.env import ReachEnv
from dqpipe.tables import read_run_episodes
from dqpipe.task import NEAR_TARGET_JUMP_RAD, EpisodeSpec, target_switch_margin

ROOT = Path(__file__).resolve().parents[1]


def agent_rows(run_dir: Path) -> list[dict]:
    return [r for r in read_run_episodes(run_dir) if r["policy"] == "agent" and r["split"] == "train"]


def summary(rows: list[dict]) -> dict:
    angles = [float(r["angle_error_rad"]) for r in rows]
    return {"episodes": len(rows),
            "angle_error_rad_mean": round(float(np.mean(angles)), 4) if rows else math.nan,
            "grasp_success_rate": round(float(np.mean([r["grasp_success"] == "True" for r in rows])), 4) if rows else math.nan}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("runs", nargs="+", type=Path, help="run folders holding metrics/eval_episodes.csv")
    parser.add_argument("--near", type=float, default=NEAR_TARGET_JUMP_RAD, help="margin (rad) under which an episode counts as near the jump")
    parser.add_argument("--scene-dir", type=Path, default=ROOT / "data" / "scene")
    parser.add_argument("--objects-manifest", type=Path, default=ROOT / "data" / "ycb" / "objects.json")
    args = parser.parse_args()
    runs = {d.name: agent_rows(d) for d in args.runs}
    object_ids = sorted({r["object_id"] for rows in runs.values() for r in rows})
    env = ReachEnv(params=load_params(ROOT / "params.yaml"), object_ids=object_ids, observation="state",
                   scene_dir=args.scene_dir, objects_manifest=args.objects_manifest)
    margins: dict[tuple, float] = {}
    for rows in runs.values():
        for r in rows:
            key = (r["object_id"], r["spawn_x_m"], r["spawn_y_m"], r["spawn_yaw_rad"])
            if key not in margins:
                spec = EpisodeSpec(r["object_id"], (float(r["spawn_x_m"]), float(r["spawn_y_m"])), float(r["spawn_yaw_rad"]))
                env.reset(seed=0, options={"episode": spec})
                margins[key] = target_switch_margin(env.task.target_quat_xyzw, env.catalogue[spec.object_id].symmetry,
                                                    env.task.reference_yaw_rad)
            r["margin"] = margins[key]
    env.close()
    result = {"near_rad": args.near, "runs": {}}
    for name, rows in runs.items():
        near = [r for r in rows if r["margin"] < args.near]  # NaN (no jump) is never near
        elsewhere = [r for r in rows if not r["margin"] < args.near]
        result["runs"][name] = {
            "all": summary(rows), "near": summary(near), "elsewhere": summary(elsewhere),
            "near_episodes": [{"object_id": r["object_id"], "margin_rad": round(r["margin"], 4),
                               "angle_error_rad": round(float(r["angle_error_rad"]), 3),
                               "grasp_success": r["grasp_success"] == "True"} for r in near],
        }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
