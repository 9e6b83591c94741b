"""A training run (the ``pretrain`` and ``finetune`` stages): SAC on the reach env, validated, resumable.

Layout of a run folder ``models/<stage>/``:
  - ``final_model.zip``: the weights after the last step;
  - ``best_model.zip``: the best validated checkpoint (criterion below) with ``best.json``;
  - ``checkpoint/``: ``model.zip``, ``replay_buffer.pkl``, ``rng.pt`` and ``state.json`` of the latest checkpoint,
    written whole and swapped in (``dqpipe.learn.checkpoint``);
  - ``tb/``: TensorBoard logs.
Metrics of the run, under ``metrics/<stage>/`` (DVC plots and metrics):
  - ``episodes.csv``: every training episode (step, return, length, final errors, object);
  - ``validation.csv``: every validation (step, mean return and final errors, success rates);
  - ``summary.json``: steps, wall time, the best validation.

Validation: every ``eval_every`` steps, ``eval_episodes`` deterministic episodes (the mean of the
policy) on a fixed list drawn from ``evaluate.episode_seed + 1`` (the test list of the evaluate
stage uses ``evaluate.episode_seed``, so validation never sees test episodes), run as the evaluation runs an
agent's (:func:`validation_rows`: ``workers`` processes, one torch thread, the reach alone).

Best checkpoint criterion: the highest validation ``success_pose`` rate (final error < 20 mm and
< ``evaluate.success_threshold_rad``); ties go to the lower mean final ``linear_error_m``.

Resume: a killed run re-started with the same inputs continues from its last checkpoint, replay
buffer and random streams included, and says so. It goes on bit for bit as the uninterrupted run: the
episode in progress at the checkpoint is started again from its own draws and stepped with the actions it
had taken, which brings the env back to the state it was in. An unfinished run lives in a work folder of
its own, named by a fingerprint of everything that shapes the run (params, code, stage, initial weights):
``.<stage>.work/<fingerprint>/`` beside the run folder (``models/.pretrain.work/...``), or under ``$DQPIPE_WORK_DIR``
(e.g. for ``dvc queue``, whose temporary workspaces are deleted when an experiment fails). Only a finished
run is moved to the run and metrics folders, each replaced whole. So DVC's checkouts (``dvc exp run``
checks out ``dvc.lock``'s outputs first, deleting unfinished ones) never touch an unfinished run, a changed
param never continues a stale one, and a mistyped ``-S`` never deletes hours of another's training.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import functools
import hashlib
import json
import os
import shutil
import signal
import sys
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import SubprocVecEnv

from dqpipe.compute_record import add_session, label, merge, package_changes, package_versions
from dqpipe.config import Params
from dqpipe.env import ReachEnv
from dqpipe.errors import DqpipeError, RunStopped
from dqpipe.evaluate import WORKER_PRELOAD, EpisodeJob, EpisodeRunner, EvaluationSetup, summarize_reach
from dqpipe.io import (
    atomic_dir,
    remove_unfinished_dirs,
    replace_dir,
    write_json_atomic,
    write_text_atomic,
)
from dqpipe.learn.agent import make_agent
from dqpipe.learn.checkpoint import latest_checkpoint
from dqpipe.learn.compute import describe
from dqpipe.learn.pace import pace_text
from dqpipe.learn.snapshots import SnapshotPoses, SnapshotScene, SnapshotSet, collect_snapshots_in_workers
from dqpipe.task import EPISODE_EVENTS, episode_list
from dqpipe.workers import job_executor, start_fork_server, worker_count

STAGES = ("pretrain", "finetune")
SNAPSHOT_STREAM = 13  # the posed scenes' seeds: apart from the training, validation and evaluation episodes
FINETUNE_STREAM = 17  # fine-tuning's agent and env seed: apart from pre-training's
EPISODE_FIELDS = ("step", "episode", "return", "length", "object_id", *EPISODE_EVENTS, "linear_error_m", "angle_error_rad")


def stage_seed(seed: int, stage: str) -> int:
    """The seed of a training stage's agent and env (its episode draws, exploration, warm-up): ``seed`` itself for
    pre-training, one derived from it for fine-tuning. Regression: both stages took ``seed``, so where they train on
    the same objects (profiles/learn.yaml) fine-tuning drew pre-training's first episodes again, one for one."""
    if stage == "pretrain":
        return seed
    return int(np.random.SeedSequence([seed, FINETUNE_STREAM]).generate_state(1)[0])


@dataclasses.dataclass(frozen=True)
class RunPaths:
    """Where one stage writes: the run folder and its metrics folder."""

    run_dir: Path
    metrics_dir: Path

    @property
    def checkpoint_dir(self) -> Path:
        return self.run_dir / "checkpoint"


WORK_DIR_ENV = "DQPIPE_WORK_DIR"


def work_root(run_dir: Path) -> Path:
    """The folder holding the unfinished runs of the stage whose output is ``run_dir``, one subfolder per
    fingerprint: ``$DQPIPE_WORK_DIR/<run_dir's name>`` where that is set, else ``.<name>.work/`` beside it."""
    run_dir = Path(run_dir)
    if os.environ.get(WORK_DIR_ENV):
        return Path(os.environ[WORK_DIR_ENV]) / run_dir.name
    return run_dir.with_name(f".{run_dir.name}.work")


def stage_settings(params: Params, stage: str):
    """(object ids, the stage's params section) of ``pretrain`` or ``finetune``."""
    if stage == "pretrain":
        return params.objects.pretrain, params.pretrain
    if stage == "finetune":
        return params.objects.train, params.finetune
    raise ValueError(f"unknown stage {stage!r}: use one of {', '.join(STAGES)}")


# The params that shape a training stage's run, as dotted keys of params.yaml: its fingerprint hashes exactly
# these, and dvc.yaml's stage lists exactly these (tests/test_dvc_deps.py), so DVC re-runs the stage and an
# unfinished run restarts on the same changes. ``workers`` is not one: no result depends on it.
SHARED_TRAINING_PARAMS = (
    "seed", "reward", "reward_form", "scene", "env", "reward_params", "sac",
    "evaluate.episode_seed", "evaluate.success_thresholds_m", "evaluate.success_threshold_rad",
)


def training_params(stage: str) -> tuple[str, ...]:
    """The dotted params.yaml keys that shape ``stage``'s run: the shared ones, its objects and its own section."""
    objects = {"pretrain": "objects.pretrain", "finetune": "objects.train"}
    if stage not in objects:
        raise ValueError(f"unknown stage {stage!r}: use one of {', '.join(STAGES)}")
    return SHARED_TRAINING_PARAMS + (objects[stage], stage)


def training_data(scene_dir: Path, objects_manifest: Path) -> tuple[Path, ...]:
    """The data a training stage reads, as dvc.yaml lists it: the scene, the objects' manifest and their folder
    (the manifest's paths are relative to its own folder)."""
    return Path(scene_dir), Path(objects_manifest), Path(objects_manifest).parent / "objects"


def _param_value(params: Params, key: str):
    value = params
    for part in key.split("."):
        value = getattr(value, part)
    return value


def tree_digest(root: Path, *, skip=lambda path: False) -> str | None:
    """sha256 of the file ``root``, or of every file under the folder ``root`` (its path relative to ``root`` and
    its bytes, in sorted order); None where there is none (the stage then names the missing input)."""
    root = Path(root)
    if root.is_file():
        return hashlib.sha256(root.read_bytes()).hexdigest()
    if not root.is_dir():
        return None
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and not skip(p)):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0")
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()


def code_fingerprint() -> str:
    """Hash of the dqpipe package (its source and its data files, ``assets/ycb_objects.csv`` among them): a
    checkpoint never resumes under changed code."""
    package = Path(__file__).resolve().parents[1]
    return tree_digest(package, skip=lambda path: "__pycache__" in path.parts or path.suffix == ".pyc")


def fingerprint(params: Params, stage: str, init_model: Path | None, data: tuple[Path, ...] = ()) -> str:
    """Hash of everything that shapes a run: the params of :func:`training_params`, the code, the initial weights
    and the contents of the ``data`` files and folders it reads (the scene, the converted objects and their
    manifest): a checkpoint only resumes a run with the same one."""
    relevant = {key: _param_value(params, key) for key in training_params(stage)}
    relevant |= {
        "stage": stage, "code": code_fingerprint(),
        "init": hashlib.sha256(init_model.read_bytes()).hexdigest() if init_model else None,
        "data": [tree_digest(path) for path in data],
    }
    text = json.dumps(relevant, default=lambda o: dataclasses.asdict(o) if dataclasses.is_dataclass(o) else str(o), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class _CsvLog:
    """An append-only CSV with a header, flushed after each row (a DVC plots file)."""

    def __init__(self, path: Path, fields, resume: bool):
        self.path, self.fields = path, list(fields)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not (resume and path.exists()):
            write_text_atomic(path, ",".join(self.fields) + "\n")

    def append(self, row: dict) -> None:
        with self.path.open("a", newline="") as handle:
            # "\n" as the header and truncate_after write: a resumed run's file is byte for byte the uninterrupted one's.
            csv.DictWriter(handle, self.fields, extrasaction="ignore", lineterminator="\n").writerow(row)

    def truncate_after(self, step: int) -> None:
        """Drop rows logged after ``step`` (they belong to work lost with a killed run)."""
        with self.path.open() as handle:
            rows = [r for r in csv.DictReader(handle) if int(r["step"]) <= step]
        text = ",".join(self.fields) + "\n" + "".join(",".join(str(r[f]) for f in self.fields) + "\n" for r in rows)
        write_text_atomic(self.path, text)


class _TrainingCallback(BaseCallback):
    """Logs episodes; every ``eval_every`` steps validates, checkpoints and keeps the best model."""

    def __init__(self, run: "TrainingRun"):
        super().__init__()
        self.run = run

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done:
                episode = info.get("episode", {})
                self.run.episode_count += 1
                self.run.episodes.append({
                    "step": self.num_timesteps, "episode": self.run.episode_count,
                    "return": episode.get("r"), "length": episode.get("l"),
                    "object_id": info["object_id"], **info["episode_events"],
                    "linear_error_m": info["linear_error_m"], "angle_error_rad": info["angle_error_rad"],
                })
        if self.num_timesteps % self.run.section.eval_every == 0:
            self.validation_due = True
        self.episode_ended = bool(np.any(self.locals["dones"]))
        return True

    def _on_rollout_end(self) -> None:
        # At a rollout's end, not at the step itself: SB3 stores a step's transition after the step's
        # callback, and updates after the rollout. A checkpoint here holds every collected transition, and
        # a resume makes the owed update first, so it continues exactly where the run stopped.
        validating = getattr(self, "validation_due", False)
        # A stop waits for an episode's end, so that a resume has no episode to replay.
        episode_ended = getattr(self, "episode_ended", False)
        if not (validating or (self.run.stop_signal is not None and episode_ended)):
            return
        self.validation_due = False
        self.model.synchronize()  # overlapped updates finish, their rollout's transitions are stored
        pending = self.num_timesteps > self.model.learning_starts
        if validating:
            self.run.validate_and_checkpoint(self.num_timesteps, update_pending=pending)
        if self.run.stop_signal is not None and episode_ended:  # a stop asked for during the validation counts too
            if self.run.last_checkpoint != self.num_timesteps:
                self.run.checkpoint(self.num_timesteps, update_pending=pending)
            raise RunStopped(f"{self.run.stage} stopped by {self.run.stop_signal} at step {self.num_timesteps} of "
                             f"{self.run.section.steps}, its checkpoint saved: re-run the stage to continue")


class TrainingRun:
    """One stage's run. ``run()`` trains to ``steps`` (resuming if it can) and writes every output."""

    def __init__(self, params: Params, stage: str, paths: RunPaths, *, scene_dir: Path, objects_manifest: Path,
                 init_model: Path | None = None, init_replay_buffer: Path | None = None, progress_bar: bool | None = None):
        self.params, self.stage, self.outputs = params, stage, paths
        self.object_ids, self.section = stage_settings(params, stage)
        self.scene_dir, self.objects_manifest = Path(scene_dir), Path(objects_manifest)
        self.init_model, self.init_replay_buffer = init_model, init_replay_buffer
        self.progress_bar = sys.stderr.isatty() if progress_bar is None else progress_bar
        self.fingerprint = fingerprint(params, stage, init_model, data=training_data(self.scene_dir, self.objects_manifest))
        # Everything is written to the run's work folder; the outputs get it when the run has finished.
        self.work_dir = work_root(paths.run_dir) / self.fingerprint
        self.paths = RunPaths(self.work_dir / "run", self.work_dir / "metrics")
        self._lock_handle = None
        self.episode_count = 0
        self.best: dict | None = None
        self.last_validated: int | None = None
        self.compute: list[dict] = []  # dqpipe.learn.compute.describe of the machines the run ran on, in session order
        self.packages: list[dict] = []  # dqpipe.compute_record.package_versions of each set the run's sessions had
        self.wall_seconds_before = 0.0  # training wall time of earlier sessions, up to the checkpoint resumed
        self.snapshot_seconds = 0.0  # this session's posed-scene collection (sac.aux_snapshots)
        self.last_checkpoint: int | None = None
        self.stop_signal: str | None = None  # set by SIGTERM or Ctrl-C: checkpoint and stop at the episode's end
        self.rendering_snapshots = False  # while the posed scenes render, a stop ends the stage within a chunk

    def _claim_work_dir(self, fresh: bool) -> None:
        """Lock the run's work folder (one process per run); a fresh start clears what a run killed before its
        first checkpoint left (its posed scenes apart). Names the other unfinished runs of the stage."""
        self.work_dir.mkdir(parents=True, exist_ok=True)
        handle = (self.work_dir / ".lock").open("w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            raise DqpipeError(f"another process is running this same {self.stage} run (its work folder {self.work_dir} is "
                              "locked): wait for it, or stop it first") from None
        self._lock_handle = handle
        if fresh:
            shutil.rmtree(self.paths.run_dir, ignore_errors=True)
            shutil.rmtree(self.paths.metrics_dir, ignore_errors=True)
        others = [d for d in self.work_dir.parent.iterdir() if d.is_dir() and d != self.work_dir]
        if others:
            size = sum(f.stat().st_size for d in others for f in d.rglob("*") if f.is_file()) / 2**30
            print(f"{self.stage}: {len(others)} other unfinished run(s) of other params or code are kept in "
                  f"{self.work_dir.parent} ({size:.1f} GiB): delete those you will not resume", flush=True)

    def _publish(self) -> None:
        """The finished run becomes the stage's outputs (the run and metrics folders, each replaced whole); its
        work folder goes."""
        self.snapshot_cache.unlink(missing_ok=True)  # a finished stage resumes nothing; DVC need not store 1 GB
        replace_dir(self.paths.run_dir, self.outputs.run_dir)
        replace_dir(self.paths.metrics_dir, self.outputs.metrics_dir)
        self.release()
        shutil.rmtree(self.work_dir, ignore_errors=True)
        with contextlib.suppress(OSError):
            self.work_dir.parent.rmdir()  # the last unfinished run of the stage

    def _resumable_state(self) -> tuple[Path, dict] | None:
        """(the folder, its state.json) of the checkpoint a resume continues from, or None to start over."""
        found = latest_checkpoint(self.paths.checkpoint_dir)
        if found is None:
            return None
        if found[1].get("fingerprint") != self.fingerprint:
            print(f"{self.stage}: the checkpoint in {found[0]} is from other params or code: starting over")
            return None
        return found

    def prepare(self) -> int:
        """Build the envs and the agent, then restore the checkpoint (a resume) or the initial weights
        (fine-tuning); return the steps already done. Every check runs before an old output is touched."""
        torch.set_num_threads(self.params.sac.torch_threads)
        sac = self.params.sac
        this_session = describe(sac)  # raises for a precision this machine lacks, before anything is touched
        resumable = self._resumable_state()
        state = resumable[1] if resumable else None
        self.env = env = training_env(self.params, self.object_ids, self.scene_dir, self.objects_manifest)
        self.validation_specs = episode_list(
            self.params.evaluate.episode_seed + 1, self.section.eval_episodes, self.object_ids,
            self.params.scene.spawn_center_xy_m, self.params.scene.spawn_half_extent_m,
        )
        if worker_count(self.params.workers, len(self.validation_specs)) > 1:
            start_fork_server(WORKER_PRELOAD)  # its imports (seconds) overlap the setup, not the first round
        fine_tuning = state is None and self.init_model is not None
        # Every check (the replay buffer's memory guard among them) runs before any old output is touched.
        continuing = self.init_model is not None
        self.model = make_agent(
            env, sac, stage_seed(self.params.seed, self.stage), tensorboard_log=str(self.paths.run_dir / "tb"),
            # Fine-tuning continues a trained agent: no second random warm-up, only its own behaviour or
            # demonstrations of the new objects before the first update.
            learning_starts=self.params.finetune.warmup_steps if continuing else None,
            warmup=self.params.finetune.warmup if continuing else None,
        )
        # Posed scenes collected by a session killed before its first checkpoint are kept too.
        cached_snapshots = SnapshotSet.load(self.snapshot_cache, self.fingerprint) if sac.aux_snapshots else None
        self._claim_work_dir(fresh=state is None)
        self.paths.run_dir.mkdir(parents=True, exist_ok=True)
        done_steps = 0
        if state is not None:
            done_steps = int(state["steps"])
            checkpoint = resumable[0]
            self.model.load_training_state(str(checkpoint / "model.zip"))
            self.model.load_replay_buffer(str(checkpoint / "replay_buffer.pkl"))
            if (checkpoint / "rng.pt").exists():
                rng = torch.load(checkpoint / "rng.pt")
                torch.set_rng_state(rng["torch"])
                if rng.get("torch_cuda") is not None and torch.cuda.is_available():
                    torch.cuda.set_rng_state_all(rng["torch_cuda"])
                self.model.restore_rng_state(rng)
                self._continue_episode(rng["env_draw"], rng["env_actions"])
            self.model.num_timesteps = done_steps
            self.model.pending_updates = sac.gradient_steps if state.get("update_pending") else 0
            self.model._episode_num = self.episode_count = int(state["episodes"])
            self.best, self.last_validated = state.get("best"), state.get("last_validated")
            self.wall_seconds_before = float(state.get("wall_seconds", 0.0))
            self.compute = list(state.get("compute", []))
            self.packages = list(state.get("packages", []))  # none in a checkpoint from before they were recorded
            print(f"{self.stage}: resuming from the checkpoint at step {done_steps} of {self.section.steps}")
        elif fine_tuning:
            self.model.load_training_state(str(self.init_model))
            if self.init_replay_buffer is not None:
                self.model.load_replay_buffer(str(self.init_replay_buffer))
        self.resumed = state is not None
        checkpoint_machines = list(self.compute)
        if add_session(self.compute, this_session) is not None:
            print(f"{self.stage}: warning: resumed on another kind of machine ({label(this_session)}; "
                  f"the checkpoint's: {', '.join(map(label, checkpoint_machines))}): summary.json's compute names both")
        packages = package_versions()
        if (last_packages := add_session(self.packages, packages)) is not None:
            print(f"{self.stage}: warning: resumed with other package versions "
                  f"({', '.join(package_changes(last_packages, packages))}): summary.json's packages names each")
        if sac.aux_snapshots and self.model.policy.aux_head is not None:
            self.model.aux_snapshots = self._collect_snapshots(cached_snapshots)
        return done_steps

    def _continue_episode(self, draw_state: dict, actions: torch.Tensor) -> None:
        """Bring the training env back to where the checkpoint left it, mid-episode: start the episode in
        progress again from its draws and step it with the actions it had been stepped with (their transitions
        are in the restored buffer already), so the resumed loop goes on from that state, bit for bit, as the
        uninterrupted run did. PyBullet in DIRECT mode repeats an episode exactly from its draws and actions; where
        it does not (e.g. resumed on another kind of machine), the run says so and goes on from the replayed state
        (the buffer then keeps the interrupted episode's start as a fragment)."""
        env = self.model.get_env()
        env.set_options({"draw_state": draw_state})
        observation = env.reset()  # takes the seed SB3's first reset would have taken
        replayed = True
        for action in actions.numpy():
            observation, _, dones, _ = env.step(action[None])
            if dones.any():  # only where the replay diverged: the env has started the next episode
                replayed = False
                break
        self.model._last_obs = observation
        self.model._last_episode_starts = np.array([len(actions) == 0 or not replayed])
        if len(actions) and not (replayed and self.model.replay_buffer.continues_from(observation)):
            print(f"{self.stage}: warning: replaying the episode in progress at the checkpoint ({len(actions)} steps) "
                  "did not reach the state it had reached: the resumed run goes on from the replayed one, no longer "
                  "bit for bit the uninterrupted run", flush=True)

    @property
    def snapshot_cache(self) -> Path:
        """The stage's posed scenes, kept in the work folder until the stage finishes: a resume reads them instead
        of collecting them again (the paper budget's 6 000 scenes take 10-20 min to render)."""
        return self.work_dir / "snapshots.npz"

    def _collect_snapshots(self, cached: SnapshotSet | None) -> SnapshotSet:
        """The stage's posed scenes for the aux head (``sac.aux_snapshots``), drawn from the run's seed and the
        stage (the same frames again on a resume), rendered by ``workers`` processes (the same frames for any number);
        ``cached``: the same scenes, saved by an earlier session of this run."""
        sac, scene = self.params.sac, self.params.scene
        started = time.perf_counter()
        snapshots = cached
        if snapshots is None:
            seed = int(np.random.SeedSequence([self.params.seed, SNAPSHOT_STREAM, STAGES.index(self.stage)]).generate_state(1)[0])
            specs = episode_list(seed, sac.aux_snapshots, self.object_ids, scene.spawn_center_xy_m, scene.spawn_half_extent_m)
            scene_of_stage = SnapshotScene(self.params, tuple(self.object_ids), self.scene_dir, self.objects_manifest)

            def stop_if_asked() -> None:  # SIGTERM or Ctrl-C: before the first step there is nothing to checkpoint
                if self.stop_signal is not None:
                    raise RunStopped(f"{self.stage} stopped by {self.stop_signal} while rendering its posed scenes, "
                                     "before its first step: re-run the stage to start it")

            self.rendering_snapshots = True
            try:
                snapshots = collect_snapshots_in_workers(scene_of_stage, specs, SnapshotPoses.from_sac(sac),
                                                         np.random.default_rng(seed), self.params.workers,
                                                         between_chunks=stop_if_asked)
            except BrokenProcessPool:
                stop_if_asked()  # a Ctrl-C reached the workers too, and ended them (dqpipe.workers)
                raise
            finally:
                self.rendering_snapshots = False
            snapshots.save(self.snapshot_cache, self.fingerprint)
        self.snapshot_seconds = time.perf_counter() - started
        source = "rendered" if cached is None else f"read from {self.snapshot_cache}"
        print(f"{self.stage}: {len(snapshots)} posed frames of {sac.aux_snapshots} scenes for the aux head "
              f"({source} in {self.snapshot_seconds:.0f} s)", flush=True)
        return snapshots

    def run(self) -> dict:
        handlers = self._stop_on_signals()
        try:
            return self._run()
        finally:
            self.release()
            for signum, handler in handlers.items():
                signal.signal(signum, handler)

    def release(self) -> None:
        """Unlock the run's work folder (``run`` does; after ``prepare`` alone, call it)."""
        if self._lock_handle is not None:
            self._lock_handle.close()
            self._lock_handle = None

    def _stop_on_signals(self) -> dict:
        """SIGTERM or Ctrl-C asks the run to stop at the end of the current episode with a checkpoint (a second
        one acts at once, as it would have). Returns the handlers replaced, to restore."""
        if threading.current_thread() is not threading.main_thread():
            return {}

        def request_stop(signum, frame):
            self.stop_signal = signal.Signals(signum).name
            for replaced_signum, handler in replaced.items():
                signal.signal(replaced_signum, handler)
            when = ("within this chunk of posed scenes (before the first step: nothing to checkpoint)"
                    if self.rendering_snapshots else "at the end of this episode, after a checkpoint")
            print(f"{self.stage}: {self.stop_signal}: stopping {when} (send it again to stop at once)", flush=True)

        replaced = {signum: signal.signal(signum, request_stop) or signal.SIG_DFL for signum in (signal.SIGTERM, signal.SIGINT)}
        return replaced

    def _run(self) -> dict:
        done_steps = self.prepare()
        env = self.env
        self.episodes = []
        self.episode_log = _CsvLog(self.paths.metrics_dir / "episodes.csv", EPISODE_FIELDS, resume=self.resumed)
        self.validation_log = _CsvLog(self.paths.metrics_dir / "validation.csv", self._validation_fields(), resume=self.resumed)
        if self.resumed:
            self.episode_log.truncate_after(done_steps)
            self.validation_log.truncate_after(done_steps)
        started = time.perf_counter()
        self._clock = (started, done_steps)
        self._interval = self._clock  # the steps since the last validation line, for its pace and ETA
        remaining = self.section.steps - done_steps
        if remaining > 0:
            self.model.learn(
                total_timesteps=remaining, callback=_TrainingCallback(self), reset_num_timesteps=not self.resumed,
                progress_bar=self.progress_bar, tb_log_name=self.stage,
            )
        else:
            # Resumed from the checkpoint of the last step, taken inside SB3's last rollout: the update SB3 made
            # after it (regression: skipped, so the final weights were one update short of the uninterrupted run's).
            self.model.finish_pending_updates()
        # SB3 collects train_freq steps at a time, so a run may end a few steps past a validation.
        if self.last_validated is None or self.model.num_timesteps - self.last_validated >= self.params.sac.train_freq:
            self.validate_and_checkpoint(self.model.num_timesteps)
        self._flush_episodes()
        self.model.save(str(self.paths.run_dir / "final_model.zip"))
        summary = {
            "stage": self.stage, "steps": int(self.model.num_timesteps), "episodes": self.episode_count,
            "wall_seconds_this_session": round(time.perf_counter() - started, 1),
            # Every session's time up to its last checkpoint (work a kill threw away is not counted).
            "wall_seconds": round(self._wall_seconds(), 1),
            "resumed_from_step": done_steps, "best": self.best, "fingerprint": self.fingerprint,
            "compute": merge(self.compute), "packages": merge(self.packages),
        }
        write_json_atomic(self.paths.metrics_dir / "summary.json", summary)
        env.close()
        if getattr(self.model, "_logger", None) is not None:
            self.model.logger.close()  # TensorBoard's files, before the run folder moves
        self._publish()
        return summary

    def _wall_seconds(self) -> float:
        """Training wall time so far, earlier sessions' (up to the checkpoint resumed) included, seconds."""
        started = getattr(self, "_clock", (time.perf_counter(), 0))[0]
        # This session's snapshot collection is training time too (a resume collects them again).
        return self.wall_seconds_before + self.snapshot_seconds + time.perf_counter() - started

    def _validation_fields(self) -> list[str]:
        thresholds = [f"success_{round(t * 1000)}mm" for t in self.params.evaluate.success_thresholds_m]
        return ["step", "mean_return", "linear_error_m", "angle_error_rad", "euler_error_rad", *thresholds, "success_pose"]

    def _flush_episodes(self) -> None:
        for row in self.episodes:
            self.episode_log.append(row)
        self.episodes = []

    def validate(self, step: int) -> dict:
        summary = summarize_reach(self._validation_rows())
        result = {"step": step, "mean_return": summary["return"]["mean"]}
        for key in ("linear_error_m", "angle_error_rad", "euler_error_rad"):
            result[key] = summary[key]["mean"]
        result.update({k: v for k, v in summary.items() if k.startswith("success_")})
        return result

    def _validation_rows(self) -> list[dict]:
        """The validation round (:func:`validation_rows`). A Ctrl-C ends its worker processes at once
        (``dqpipe.workers``): the round then runs again in this process, so the checkpoint after it still comes."""
        where = dict(weights=self.work_dir / "validation_model.zip", scene_dir=self.scene_dir,
                     objects_manifest=self.objects_manifest)
        try:
            return validation_rows(self.model, self.params, self.object_ids, self.validation_specs, **where)
        except BrokenProcessPool:
            if self.stop_signal is None:
                raise
            print(f"{self.stage}: {self.stop_signal} ended the validation's worker processes: running its episodes in "
                  "this process, then the checkpoint", flush=True)
            return validation_rows(self.model, dataclasses.replace(self.params, workers=1), self.object_ids,
                                   self.validation_specs, **where)

    @staticmethod
    def _better(candidate: dict, best: dict | None) -> bool:
        if best is None:
            return True
        return (candidate["success_pose"], -candidate["linear_error_m"]) > (best["success_pose"], -best["linear_error_m"])

    def validate_and_checkpoint(self, step: int, update_pending: bool = False) -> None:
        self.last_validated = step
        result = self.validate(step)
        self.validation_log.append(result)
        if self._better(result, self.best):
            self.best = result
            self.model.save(str(self.paths.run_dir / "best_model.zip"))
            write_json_atomic(self.paths.run_dir / "best.json", result)
        self.checkpoint(step, update_pending)
        since, since_step = getattr(self, "_interval", (time.perf_counter(), step))
        now = time.perf_counter()
        pace = pace_text((step - since_step) / max(now - since, 1e-9), since_step, step, self.section.steps,
                         self.model.learning_starts, " since the last validation", "ETA after the next validation")
        self._interval = (now, step)  # the next interval includes this validation and checkpoint
        print(f"{self.stage}: step {step}/{self.section.steps} ({pace}): "
              f"validation success_pose {result['success_pose']:.2f}, "
              f"final error {result['linear_error_m'] * 1000:.1f} mm / {result['angle_error_rad']:.3f} rad", flush=True)

    def checkpoint(self, step: int, update_pending: bool = False) -> None:
        """Save what a resume needs (weights, optimizers, replay buffer, logs, and the random streams: torch's, the
        model's own and the draws of the training env's episode in progress) at ``step``: at a rollout's end,
        ``update_pending`` if SB3 updates after it."""
        self._flush_episodes()
        self.last_checkpoint = step
        # Written whole beside the last one, then swapped in: a kill at any moment leaves one to resume from
        # (writing the replay buffer takes seconds; in place, a kill then lost the whole run).
        remove_unfinished_dirs(self.paths.checkpoint_dir)
        with atomic_dir(self.paths.checkpoint_dir) as checkpoint:
            self.model.save(str(checkpoint / "model.zip"))
            self.model.save_replay_buffer(str(checkpoint / "replay_buffer.pkl"))
            env = self.model.get_env()
            [env_draw], [env_actions] = env.get_attr("episode_draw_state"), env.get_attr("episode_actions")
            actions = torch.from_numpy(np.stack(env_actions)) if env_actions else torch.zeros((0, *env.action_space.shape))
            # CUDA's generator too where present: the actor samples from it on a GPU.
            torch.save({"torch": torch.get_rng_state(), **self.model.rng_state(), "env_draw": env_draw,
                        "env_actions": actions,
                        "torch_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None},
                       checkpoint / "rng.pt")
            write_json_atomic(checkpoint / "state.json", {
                "fingerprint": self.fingerprint, "steps": step, "episodes": self.episode_count, "best": self.best,
                "update_pending": update_pending, "last_validated": self.last_validated,
                "wall_seconds": self._wall_seconds(), "compute": self.compute, "packages": self.packages,
            })


def validation_rows(model, params: Params, object_ids, specs, *, weights: Path, scene_dir: Path,
                    objects_manifest: Path) -> list[dict]:
    """A validation round: ``model``'s deterministic episodes on ``specs`` (the reach alone), run as the evaluation
    runs an agent's. The weights of this moment are saved to ``weights`` for ``params.workers`` processes to load;
    each episode runs in an env of its own, the agent acting with one torch thread. So the rows are the same for
    any worker count and any ``sac.torch_threads``."""
    model.save(str(weights))
    runner = EpisodeRunner(EvaluationSetup(params, Path(weights), Path(scene_dir), Path(objects_manifest)))
    jobs = [EpisodeJob("agent", tuple(object_ids), spec, grasp=False) for spec in specs]
    with job_executor(runner, worker_count(params.workers, len(jobs)), preload=WORKER_PRELOAD) as submit:
        futures = [submit(job) for job in jobs]
        return [{"episode": index, **future.result()[0]} for index, future in enumerate(futures)]


def make_env(params: Params, object_ids, scene_dir: Path, objects_manifest: Path) -> ReachEnv:
    """The reach env a training stage steps (privileged where the learner needs the true target)."""
    return ReachEnv(reward=params.reward, object_ids=object_ids, params=params, scene_dir=scene_dir,
                    objects_manifest=objects_manifest, privileged=needs_target(params.sac))


def _monitored_env(params: Params, object_ids, scene_dir: Path, objects_manifest: Path) -> Monitor:
    return Monitor(make_env(params, object_ids, scene_dir, objects_manifest))


def training_env(params: Params, object_ids, scene_dir: Path, objects_manifest: Path):
    """The env the learner collects from: in this process, or with ``sac.overlap`` in a subprocess of its
    own, so that PyBullet steps on one core while the updates run on the other (a thread would share
    Python's GIL with PyBullet's C calls and gain little)."""
    if not params.sac.overlap:
        return make_env(params, object_ids, scene_dir, objects_manifest)
    factory = functools.partial(_monitored_env, params, tuple(object_ids), Path(scene_dir), Path(objects_manifest))
    return SubprocVecEnv([factory], start_method="forkserver")


def needs_target(sac) -> bool:
    """Whether the env must give the privileged target pose: for an asymmetric critic, the aux head or
    the state-based check."""
    return sac.asymmetric or sac.encoder in ("aux", "aux_only", "state")


def pretrained_inputs(pretrain_dir: Path, keep_replay_buffer: bool) -> tuple[Path, Path | None]:
    """The pre-training run's best weights (and its replay buffer if kept); AssetError names the fix."""
    from dqpipe.errors import AssetError

    model = pretrain_dir / "best_model.zip"
    if not model.exists():
        raise AssetError(f"{model} not found: run `dvc repro pretrain` first")
    buffer = pretrain_dir / "checkpoint" / "replay_buffer.pkl"
    if keep_replay_buffer and not buffer.exists():
        raise AssetError(f"{buffer} not found: re-run `dvc repro pretrain --force`, or set finetune.keep_replay_buffer: false")
    return model, (buffer if keep_replay_buffer else None)
