"""Where a training run's time goes: env steps alone, the real training loop, one validation round.

In one process, on the scene the ``scene`` stage built, with the params of ``--params`` (plus ``--set``):

- (a) ``env``: the training env (privileged as in training) stepped with uniform random actions, resets included;
- (d) ``minimal_scene``: the same bodies (table, robot, object) in a bare PyBullet world, only the
  ``env.physics_substeps`` physics steps and the three camera renders per step: the floor of an env step;
  (a) and (d) are timed in alternating blocks, so load from other processes hits both alike;
- (b) ``training``: ``ImageSAC.learn`` (collection plus updates at ``sac.train_freq``, ``sac.batch_size``)
  after the replay buffer holds more than ``learning_starts`` transitions;
- (c) ``validation``: one validation round (``pretrain.eval_episodes`` deterministic episodes, or
  ``--validation-episodes`` scaled up to it), in ``workers`` processes as a training run's.

From those: ``training_over_env`` (b/a per env step), ``env_over_minimal`` (a/d), and the projected wall time
of a full run with these params: pre-training and fine-tuning steps (warm-up steps at env speed, the rest at
training speed) plus every validation round. Prints one JSON object; figures live in ``benchmarks/RESULTS.md``.

    .venv/bin/python benchmarks/bench_training.py [--env-steps 400] [--train-steps 600] [--set sac.train_freq=1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

# PyBullet prints banners on stdout: send fd 1 to stderr, so stdout carries only the JSON.
JSON_OUT = os.fdopen(os.dup(1), "w")
sys.stdout.flush()
os.dup2(2, 1)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from dqpipe.cli import add_scene_options, exit_status
from dqpipe.learn.agent import make_agent  # noqa: E402
from dqpipe.learn.compute import describe  # noqa: E402
from dqpipe.learn.train import make_env, training_env, validation_rows  # noqa: E402
from dqpipe.profile import params_with  # noqa: E402
from dqpipe.sim.robot import Robot  # noqa: E402
from dqpipe.sim.world import World  # noqa: E402
from dqpipe.task import episode_list, sample_episode  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class MinimalScene:
    """The env's bodies in a bare world: a step is only the physics substeps and the three renders."""

    def __init__(self, params, scene_dir: Path, object_urdf: Path, object_z_m: float):
        self.world = World.from_scene(params.scene)
        self.world.add_table()
        self.robot = Robot(self.world, scene_dir, params.scene, params.env)
        self.robot.reset(np.random.default_rng(0))
        spawn = self.world.base_to_world([*params.scene.spawn_center_xy_m, object_z_m])
        self.world.load_object(object_urdf, spawn, (0.0, 0.0, 0.0, 1.0))
        self.substeps = params.env.physics_substeps
        self.frame = 0

    def step(self) -> np.ndarray:
        # Keep the arm moving (small joint sweeps), so that physics and the wrist view change every step.
        self.frame += 1
        self.robot.arm.command_joints(self.robot.home_q + 0.05 * np.sin(0.3 * self.frame + np.arange(6)))
        self.world.step(self.substeps)
        return self.robot.cameras.render_all()

    def close(self) -> None:
        self.world.close()


def timed_steps(step, count: int) -> list[float]:
    seconds = []
    for _ in range(count):
        start = time.perf_counter()
        step()
        seconds.append(time.perf_counter() - start)
    return seconds


def validation_rounds(steps: int, eval_every: int) -> int:
    """Validations in a stage of ``steps``: at each multiple of ``eval_every`` and at the end."""
    return steps // eval_every + (1 if steps % eval_every else 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_options(parser, ROOT, "sac.train_freq=1")
    parser.add_argument("--env-steps", type=int, default=400, help="timed steps of (a) and of (d) each")
    parser.add_argument("--train-steps", type=int, default=600, help="timed env steps of (b)")
    parser.add_argument("--warmup-steps", type=int, default=30, help="untimed training steps before (b)")
    parser.add_argument("--validation-episodes", type=int, default=10, help="episodes of (c), scaled to a full round")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    params = params_with(args.params, args.assignments)
    sac = params.sac
    torch.set_num_threads(sac.torch_threads)
    object_ids = params.objects.pretrain  # a tuple of ids: one object or several

    env = make_env(params, object_ids, args.scene_dir, args.objects_manifest)
    rng = np.random.default_rng(args.seed)
    env.reset(seed=args.seed)
    info = env.catalogue[object_ids[0]]  # the bare scene holds one object
    minimal = MinimalScene(params, args.scene_dir, info.urdf, env.robot.table_top_base_z_m + info.com_height_m)

    def env_step() -> None:
        _, _, _, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        if truncated:
            env.reset(options={"episode": sample_episode(rng, object_ids, params.scene.spawn_center_xy_m,
                                                         params.scene.spawn_half_extent_m)})

    def interleaved(count: int, block: int = 20) -> tuple[list[float], list[float]]:
        env_s, minimal_s = [], []
        timed_steps(env_step, 5), timed_steps(minimal.step, 5)  # warm caches
        while len(env_s) < count:
            env_s += timed_steps(env_step, block)
            minimal_s += timed_steps(minimal.step, block)
        return env_s, minimal_s

    env_before, minimal_s = interleaved(args.env_steps)

    # (b): fill the buffer past learning_starts and warm the update up (untimed), then time the loop itself.
    learning_starts = max(sac.batch_size, 2 * sac.train_freq)
    learner_env = training_env(params, object_ids, args.scene_dir, args.objects_manifest)
    model = make_agent(learner_env, sac, args.seed, learning_starts=learning_starts)
    model.learn(total_timesteps=learning_starts + args.warmup_steps)
    updates_before = model._n_updates
    start = time.perf_counter()
    model.learn(total_timesteps=args.train_steps, reset_num_timesteps=False)
    training_s = (time.perf_counter() - start) / args.train_steps
    updates = model._n_updates - updates_before

    env_after, minimal_after = interleaved(args.env_steps // 2)
    minimal_s += minimal_after
    # Means, as (b) is a mean: an episode's reset lands in one step and belongs to the cost of stepping.
    env_s = statistics.mean(env_before + env_after)

    # (c): one validation round on the validation list, as TrainingRun.validate runs it (``workers`` processes).
    learner_env.close()
    specs = episode_list(params.evaluate.episode_seed + 1, args.validation_episodes, object_ids,
                         params.scene.spawn_center_xy_m, params.scene.spawn_half_extent_m)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        validation_rows(model, params, object_ids, specs, weights=Path(scratch) / "model.zip", scene_dir=args.scene_dir,
                        objects_manifest=args.objects_manifest)
    per_episode_s = (time.perf_counter() - start) / len(specs)

    # The projected full run with these params.
    def stage_seconds(steps: int, warmup: int, eval_every: int, eval_episodes: int) -> float:
        warmup = min(warmup, steps)
        rounds = validation_rounds(steps, eval_every)
        return warmup * env_s + (steps - warmup) * training_s + rounds * eval_episodes * per_episode_s

    pretrain_s = stage_seconds(params.pretrain.steps, sac.learning_starts, params.pretrain.eval_every,
                               params.pretrain.eval_episodes)
    finetune_s = stage_seconds(params.finetune.steps, params.finetune.warmup_steps, params.finetune.eval_every,
                               params.finetune.eval_episodes)
    minimal_mean = statistics.mean(minimal_s)
    ms = lambda seconds: round(1000 * seconds, 2)  # noqa: E731
    report = {
        "benchmark": "training",
        "params": {"train_freq": sac.train_freq, "gradient_steps": sac.gradient_steps, "batch_size": sac.batch_size,
                   "torch_threads": sac.torch_threads, "encoder": sac.encoder, "resolution": params.scene.camera_resolution,
                   "physics_substeps": params.env.physics_substeps, "workers": params.workers,
                   "assignments": args.assignments},
        "env_step_ms": ms(env_s),
        "env_step_median_ms": ms(statistics.median(env_before + env_after)),
        "minimal_scene_step_ms": ms(minimal_mean),
        "training_step_ms": ms(training_s),
        "updates_timed": updates,
        "validation_episode_s": round(per_episode_s, 3),
        "validation_round_s": round(per_episode_s * params.pretrain.eval_episodes, 1),
        "training_over_env": round(training_s / env_s, 3),
        "env_over_minimal": round(env_s / minimal_mean, 3),
        "projected_full_run_min": {
            "pretrain": round(pretrain_s / 60, 1), "finetune": round(finetune_s / 60, 1),
            "total": round((pretrain_s + finetune_s) / 60, 1),
            "steps": params.pretrain.steps + params.finetune.steps,
        },
        "timed_steps": {"env": len(env_before) + len(env_after), "minimal_scene": len(minimal_s),
                        "training": args.train_steps, "validation_episodes": len(specs)},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
                    "load_average_1min": round(os.getloadavg()[0], 2), "compute": describe(sac)},
        "note": "mean ms per env step (env: resets included; training: collection, updates and resets); "
                "projection = warm-up steps at env speed + the rest at training speed + validation rounds",
    }
    env.close(), minimal.close()
    JSON_OUT.write(json.dumps(report, indent=1) + "\n")
    JSON_OUT.flush()


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
