"""How often the Euler baseline's angle reads ~2π for a pose at its target (JSON).

``dqpipe.euler.euler_distance`` is the L2 norm of the raw difference of XYZ Euler angles, unwrapped. The grasp
target points the tool down (roll π), which is where roll's branch cut lies: a tool a hair either side of it reads
roll ≈ +π or ≈ −π, so two nearly equal orientations read ~2π apart. This measures how much of the Euler
baseline's signal that costs, two ways:
  - ``--runs``: the final poses of finished runs (``metrics/eval_episodes.csv``): per policy, the share of
    episodes that end within 0.1 rad of their target (geodesic, ``angle_error_rad``) yet read above π in
    ``euler_error_rad``;
  - ``--episodes N``: N scripted-oracle reach episodes of the evaluation list in the real env under
    ``reward: euler``, step by step: the share of steps whose Euler angle reads above π while the geodesic angle
    is below 0.1 rad; the share of steps the raw Euler Eq. 9 punishes although each Euler-angle difference
    wrapped to (−π, π] (``dqpipe.euler.wrapped_euler_distance``, ``reward: euler_wrapped``'s angle) shrank with the distance;
    and the steps whose raw angle jumps by more than π (each such jump moves the progress form's potential
    λr·θ by ~2 in one step, k·2 = 60 of reward at the default ``progress_scale``).
Run from the repository root after ``dvc repro scene``:
    python benchmarks/euler_seam.py [--runs results/paper-budget/runs/*] [--episodes 20] [--set KEY=VALUE ...]
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from dqpipe import rewards
from dqpipe.cli import add_scene_options, exit_status
from dqpipe.env import ReachEnv
from dqpipe.evaluate import evaluation_episodes, oracle_policy
from dqpipe.profile import params_with
from dqpipe.tables import read_run_episodes

ROOT = Path(__file__).resolve().parents[1]
AT_TARGET_RAD = 0.1  # "at its target": a geodesic angle below this


def finished_runs(run_dirs: list[Path]) -> dict:
    """Per run and policy (training objects): episodes, and the share at their target that read above π."""
    out = {}
    for run_dir in run_dirs:
        rows = [r for r in read_run_episodes(run_dir) if r["split"] == "train"]  # a folder without: one line
        per_policy = {}
        for policy in sorted({r["policy"] for r in rows}):
            own = [r for r in rows if r["policy"] == policy]
            at_target = [r for r in own if float(r["angle_error_rad"]) < AT_TARGET_RAD]
            seam = [r for r in at_target if float(r["euler_error_rad"]) > np.pi]
            per_policy[policy] = {
                "episodes": len(own), "at_target": len(at_target), "at_target_reading_above_pi": len(seam),
                "mean_angle_error_rad": round(float(np.mean([float(r["angle_error_rad"]) for r in own])), 4),
                "mean_euler_error_rad": round(float(np.mean([float(r["euler_error_rad"]) for r in own])), 4),
            }
        out[run_dir.name] = per_policy
    return out


def oracle_steps(params, episodes: int, scene_dir: Path, objects_manifest: Path) -> dict:
    """Scripted-oracle reach episodes under ``reward: euler``: what the raw Euler angle reads at each step."""
    env = ReachEnv(params=params, object_ids=params.objects.train, observation="state", reward="euler",
                   reward_form="eq9", scene_dir=scene_dir, objects_manifest=objects_manifest)
    steps = seam_steps = near_steps = punished = wrapped_positive = punished_but_wrapped_positive = crossings = 0
    wrapped_error = rewards.error_function("euler_wrapped")

    def wrapped(info):  # the same pose measured by reward: euler_wrapped
        return wrapped_error(info["tcp_position"], info["tcp_quaternion_xyzw"], info["target_position"],
                             info["target_quaternion_xyzw"])

    for spec in evaluation_episodes(params, params.objects.train)[:episodes]:
        _, info = env.reset(seed=spec.reset_seed, options={"episode": spec})  # as the evaluation replays it
        raw_before = info["euler_error_rad"]
        previous = wrapped(info)
        truncated = False
        while not truncated:
            _, reward, _, truncated, info = env.step(oracle_policy(None, env))
            error = wrapped(info)
            improved = rewards.reward(error, previous, params.reward_params, form="eq9") > 0
            steps += 1
            near = info["angle_error_rad"] < AT_TARGET_RAD
            near_steps += near
            seam_steps += near and info["euler_error_rad"] > np.pi
            punished += reward < 0
            wrapped_positive += improved
            punished_but_wrapped_positive += reward < 0 and improved
            crossings += abs(info["euler_error_rad"] - raw_before) > np.pi  # the raw angle jumped across the seam
            raw_before = info["euler_error_rad"]
            previous = error
    env.close()
    return {"episodes": episodes, "steps": steps, "steps_at_target": near_steps,
            "steps_at_target_reading_above_pi": seam_steps, "steps_punished_raw": punished,
            "steps_rewarded_wrapped": wrapped_positive,
            "steps_punished_raw_but_rewarded_wrapped": punished_but_wrapped_positive,
            "steps_crossing_the_seam": crossings}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="*", type=Path, default=sorted((ROOT / "results" / "paper-budget" / "runs").glob("*")),
                        help="finished run folders (metrics/eval_episodes.csv)")
    parser.add_argument("--episodes", type=int, default=20, help="oracle episodes in the env (0: none)")
    add_scene_options(parser, ROOT, "env.max_steps=20")
    args = parser.parse_args()
    params = params_with(args.params, args.assignments)
    started = time.perf_counter()
    result = {"at_target_rad": AT_TARGET_RAD, "finished_runs": finished_runs(args.runs)}
    if args.episodes:
        result["oracle_in_the_env"] = oracle_steps(params, args.episodes, args.scene_dir, args.objects_manifest)
    result["seconds"] = round(time.perf_counter() - started, 1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
