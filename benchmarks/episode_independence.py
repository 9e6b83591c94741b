"""Does an episode's result depend on the episodes run before it in the same env? (JSON)

An episode's reset puts the robot's joints, the gripper and the object back exactly (the joint states after a
reset are equal), but PyBullet keeps more than the joint states between steps (its contact and solver caches),
so the physics after a reset in a world that had stepped differed in the last bits from that of a fresh env
(until the env built a new world for each episode after a stepped one, session 28). This runs episodes with the
scripted oracle (or ``--policy random``: uniform actions, a function of the episode's draw and the step, so the
same in either env), grasp included unless ``--no-grasp``, once in one env in order and once each in a fresh
env, and reports how far the two differ:
  - ``--draws evaluation`` (the default): the first ``--episodes`` evaluation episodes of the training objects, as
    the evaluate stage ran them until it ran each in an env of its own (``dqpipe.evaluate.run_episode_alone``);
  - ``--draws training``: ``--episodes`` episodes drawn as a training run draws them (the env's own stream from
    ``seed``), each replayed in a fresh env from its draw state, as a resumed run replays the episode in progress.
Run from the repository root after ``dvc repro scene``:
    python benchmarks/episode_independence.py [--episodes N] [--draws evaluation|training] [--no-grasp]
        [--policy oracle|random] [--set KEY=VALUE ...]
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from dqpipe.cli import add_scene_options, exit_status
from dqpipe.env import ReachEnv
from dqpipe.evaluate import evaluation_episodes, oracle_policy, run_episodes, run_episodes_alone
from dqpipe.profile import params_with

ROOT = Path(__file__).resolve().parents[1]
COMPARED = ("linear_error_m", "angle_error_rad", "return", "grasp_lift_m", "grasp_success")


def random_policy(observation, env) -> np.ndarray:
    """Uniform actions in [-1, 1] drawn from the episode's object position and the step: the same in any env."""
    task = env.unwrapped.task
    x, y = task.episode.position_xy_m
    rng = np.random.default_rng([int(abs(x) * 1e9), int(abs(y) * 1e9), task.steps])
    return rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32)


def training_episode(env, policy, **reset_kwargs) -> dict:
    """A reach episode as training runs one: ``env.reset(**reset_kwargs)`` draws it (from the env's own stream, or
    from ``options={"draw_state": ...}`` as a resume replays it), then ``policy`` steps it to its end. Returns its
    draw state, return and final errors."""
    env.reset(**reset_kwargs)
    row = {"draw_state": env.unwrapped.episode_draw_state, "return": 0.0}
    truncated = False
    while not truncated:
        _, reward, _, truncated, info = env.step(policy(None, env))
        row["return"] += reward
    return {**row, "linear_error_m": info["linear_error_m"], "angle_error_rad": info["angle_error_rad"]}


def rate(rows: list[dict]) -> float:
    return round(sum(bool(r["grasp_success"]) for r in rows) / len(rows), 4)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--no-grasp", action="store_true", help="reach episodes alone, no grasp after them")
    parser.add_argument("--policy", choices=("oracle", "random"), default="oracle")
    parser.add_argument("--draws", choices=("evaluation", "training"), default="evaluation",
                        help="the evaluation list, or episodes drawn as training draws them (reach only)")
    add_scene_options(parser, ROOT, "env.max_steps=10")
    args = parser.parse_args()
    params = params_with(args.params, args.assignments)
    grasp = None if args.no_grasp else params.evaluate.grasp
    specs = evaluation_episodes(params, params.objects.train)[: args.episodes]

    def make_env():
        return ReachEnv(params=params, object_ids=params.objects.train, observation="state",
                        scene_dir=args.scene_dir, objects_manifest=args.objects_manifest)

    policy = {"oracle": oracle_policy, "random": random_policy}[args.policy]
    started = time.perf_counter()
    env = make_env()
    if args.draws == "training":
        grasp = None  # training episodes end without one
        in_order = [training_episode(env, policy, seed=params.seed if index == 0 else None)
                    for index in range(args.episodes)]
        alone = []
        for row in in_order:  # each replayed in a fresh env from its draw state, as a resume does
            fresh = make_env()
            alone.append(training_episode(fresh, policy, options={"draw_state": row["draw_state"]}))
            fresh.close()
    else:
        in_order = run_episodes(env, policy, specs, grasp=grasp)
        alone = run_episodes_alone(make_env, policy, specs, grasp=grasp)  # each as the evaluate stage runs it
    env.close()
    keys = [k for k in COMPARED if k in in_order[0]]
    differing = [i for i, (a, b) in enumerate(zip(in_order, alone)) if any(a[k] != b[k] for k in keys)]
    largest = {k: max(abs(float(a[k]) - float(b[k])) for a, b in zip(in_order, alone)) for k in keys}
    print(json.dumps({
        "episodes": len(in_order), "draws": args.draws, "policy": args.policy, "grasp": grasp is not None,
        "episodes_that_differ": len(differing), "first_that_differs": differing[0] if differing else None,
        "largest_difference": largest,
        "grasp_outcomes_that_differ": sum(a.get("grasp_success") != b.get("grasp_success") for a, b in zip(in_order, alone)),
        "grasp_success_rate": {"in_order": rate(in_order), "each_alone": rate(alone)} if grasp is not None else None,
        "seconds": round(time.perf_counter() - started, 1),
    }, indent=1))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
