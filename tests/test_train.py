"""Tiny real training runs (SB3 SAC on the real reach env): outputs, reload, resume, repeatability."""

import csv
import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from processes import group_processes, wait_until_group_ends

from dqpipe.compute_record import package_versions
from dqpipe.errors import ConfigError, DqpipeError, RunStopped
from dqpipe.learn.agent import ImageSAC
from dqpipe.learn.checkpoint import latest_checkpoint
from dqpipe.learn.compute import describe
from dqpipe.learn.train import RunPaths, TrainingRun, fingerprint, pretrained_inputs


@pytest.fixture(scope="module")
def tiny_params(small_params):
    p = small_params
    return dataclasses.replace(
        p,
        scene=dataclasses.replace(p.scene, camera_resolution=24),
        env=dataclasses.replace(p.env, max_steps=8),
        sac=dataclasses.replace(p.sac, batch_size=8, buffer_size=300, learning_starts=16, torch_threads=1),
        pretrain=dataclasses.replace(p.pretrain, steps=48, eval_every=24, eval_episodes=2),
        finetune=dataclasses.replace(p.finetune, steps=24, eval_every=24, eval_episodes=2, keep_replay_buffer=True,
                                     warmup_steps=8),
        workers=1,  # posed scenes in this process (tests/test_snapshots.py renders them in worker processes)
    )


def run(params, stage, root, scene_assets, **kwargs):
    paths = RunPaths(root / "models" / stage, root / "metrics" / stage)
    return TrainingRun(params, stage, paths, scene_dir=scene_assets.scene_dir,
                       objects_manifest=scene_assets.objects_manifest, progress_bar=False, **kwargs).run(), paths


@pytest.mark.parametrize("reward", ["dq", "euler"])
def test_pretrain_then_finetune_write_every_output_and_reload(tiny_params, scene_assets, tmp_path, reward):
    params = dataclasses.replace(tiny_params, reward=reward)
    summary, paths = run(params, "pretrain", tmp_path, scene_assets)
    assert summary["steps"] >= 48 and summary["best"] is not None
    for name in ("final_model.zip", "best_model.zip", "best.json", "checkpoint/model.zip", "checkpoint/replay_buffer.pkl", "checkpoint/state.json"):
        assert (paths.run_dir / name).exists(), name
    validation = (paths.metrics_dir / "validation.csv").read_text().splitlines()
    assert validation[0].startswith("step,mean_return,linear_error_m") and len(validation) == 3  # steps 24 and 48
    assert len((paths.metrics_dir / "episodes.csv").read_text().splitlines()) == 1 + 48 // 8

    init_model, init_buffer = pretrained_inputs(paths.run_dir, keep_replay_buffer=True)
    summary, paths = run(params, "finetune", tmp_path, scene_assets, init_model=init_model, init_replay_buffer=init_buffer)
    model = ImageSAC.load(paths.run_dir / "best_model.zip", device="cpu")
    observation = {k: np.asarray(v) for k, v in model.observation_space.sample().items()}
    first, _ = model.predict(observation, deterministic=True)
    again, _ = model.predict(observation, deterministic=True)
    np.testing.assert_array_equal(first, again)


def test_seeded_runs_are_repeatable(tiny_params, scene_assets, tmp_path):
    params = dataclasses.replace(tiny_params, pretrain=dataclasses.replace(tiny_params.pretrain, steps=24))
    run(params, "pretrain", tmp_path / "a", scene_assets)
    run(params, "pretrain", tmp_path / "b", scene_assets)
    a = (tmp_path / "a" / "metrics" / "pretrain" / "validation.csv").read_text()
    b = (tmp_path / "b" / "metrics" / "pretrain" / "validation.csv").read_text()
    assert a == b
    episodes = lambda root: (root / "metrics" / "pretrain" / "episodes.csv").read_text()  # noqa: E731
    assert episodes(tmp_path / "a") == episodes(tmp_path / "b")


@pytest.mark.slow
def test_overlapped_run_steps_its_env_in_a_subprocess_and_logs_every_episode(tiny_params, scene_assets, tmp_path):
    from stable_baselines3.common.vec_env import SubprocVecEnv

    params = dataclasses.replace(tiny_params, sac=dataclasses.replace(tiny_params.sac, overlap=True),
                                 pretrain=dataclasses.replace(tiny_params.pretrain, steps=48, eval_every=24))
    paths = RunPaths(tmp_path / "models" / "pretrain", tmp_path / "metrics" / "pretrain")
    training = TrainingRun(params, "pretrain", paths, scene_dir=scene_assets.scene_dir,
                           objects_manifest=scene_assets.objects_manifest, progress_bar=False)
    training.prepare()
    assert isinstance(training.env, SubprocVecEnv)
    training.env.close()
    training.release()
    summary, paths = run(params, "pretrain", tmp_path, scene_assets)
    assert summary["steps"] >= 48
    with (paths.metrics_dir / "episodes.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 48 // 8 and all(row["return"] not in ("", "None") and int(row["length"]) == 8 for row in rows)


def test_oversized_buffer_is_refused_before_any_step(tiny_params, scene_assets, tmp_path):
    params = dataclasses.replace(tiny_params, sac=dataclasses.replace(tiny_params.sac, buffer_size=10**9))
    with pytest.raises(ConfigError, match=r"sac.buffer_size=1000000000 needs .* use sac.buffer_size <= \d+"):
        run(params, "pretrain", tmp_path, scene_assets)
    assert not (tmp_path / "metrics" / "pretrain" / "episodes.csv").exists()


@pytest.mark.slow
def test_killed_run_resumes_from_its_checkpoint(tiny_params, scene_assets, tmp_path):
    """A real kill (SIGKILL after the first checkpoint), then a re-run continues from it."""
    params = dataclasses.replace(tiny_params, pretrain=dataclasses.replace(tiny_params.pretrain, steps=96, eval_every=24))
    steps = params.pretrain.steps
    params_file = tmp_path / "params.json"
    params_file.write_text(json.dumps(dataclasses.asdict(params)))
    script = f"""
import json, dataclasses, sys
from pathlib import Path
from dqpipe.config import params_from_dict
from dqpipe.learn.train import RunPaths, TrainingRun
params = params_from_dict(json.loads(Path({str(params_file)!r}).read_text()))
TrainingRun(params, "pretrain", RunPaths(Path({str(tmp_path / 'run')!r}), Path({str(tmp_path / 'metrics')!r})),
            scene_dir=Path({str(scene_assets.scene_dir)!r}), objects_manifest=Path({str(scene_assets.objects_manifest)!r}),
            progress_bar=False).run()
"""
    work = TrainingRun(params, "pretrain", RunPaths(tmp_path / "run", tmp_path / "metrics"), scene_dir=scene_assets.scene_dir,
                       objects_manifest=scene_assets.objects_manifest).work_dir
    assert work == tmp_path / ".run.work" / work.name  # beside the run folder, one per fingerprint
    state = work / "run" / "checkpoint" / "state.json"
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while not state.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    process.kill()
    process.wait()
    assert state.exists(), "no checkpoint was written before the kill"
    # What DVC's checkout does to unfinished outputs before `dvc exp run` (and a user might do by hand):
    # the stage's output folders go. The unfinished run lives elsewhere and is not lost.
    shutil.rmtree(tmp_path / "run", ignore_errors=True)
    shutil.rmtree(tmp_path / "metrics", ignore_errors=True)
    killed_state = json.loads(state.read_text())
    killed_at = killed_state["steps"]
    assert killed_at < steps and killed_state["wall_seconds"] > 0
    [this_machine] = killed_state["compute"]
    assert this_machine == describe(params.sac)
    [these_packages] = killed_state["packages"]
    assert these_packages == package_versions() and "pybullet" not in this_machine  # a record of their own
    # The checkpoint as if its sessions had run here, then on another kind of machine with an older pybullet: the run
    # resumed here must say so (regression: it compared with every session's, and this machine was among them).
    other = {**this_machine, "precision": "bf16" if this_machine["precision"] == "fp32" else "fp32", "processor": "Other CPU"}
    older = {**these_packages, "pybullet": "3.0.0"}
    state.write_text(json.dumps({**killed_state, "compute": [this_machine, other], "packages": [these_packages, older]}))
    finished = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert f"resuming from the checkpoint at step {killed_at}" in finished.stdout
    assert "pretrain: warning: resumed on another kind of machine" in finished.stdout
    summary = json.loads((tmp_path / "metrics" / "summary.json").read_text())
    assert summary["steps"] >= steps and summary["resumed_from_step"] == killed_at
    assert summary["compute"]["precision"] == f"{this_machine['precision']} | {other['precision']}"
    assert summary["compute"]["processor"] == f"{this_machine['processor']} | Other CPU"
    assert f"pretrain: warning: resumed with other package versions (pybullet 3.0.0 → {these_packages['pybullet']})" \
        in finished.stdout
    assert summary["packages"] == {**these_packages, "pybullet": f"{these_packages['pybullet']} | 3.0.0"}
    # The run's wall time counts the killed session's up to its checkpoint, not only the resumed one's.
    assert summary["wall_seconds"] == pytest.approx(killed_state["wall_seconds"] + summary["wall_seconds_this_session"], abs=0.2)
    validated = [int(line.split(",")[0]) for line in (tmp_path / "metrics" / "validation.csv").read_text().splitlines()[1:]]
    assert validated == sorted(set(validated)) and validated[-1] >= steps  # no duplicate validations after the resume
    assert (tmp_path / "run" / "checkpoint" / "state.json").exists() and not (tmp_path / ".run.work").exists()


@pytest.mark.slow
def test_sigterm_stops_a_run_at_an_episode_end_with_a_checkpoint_it_resumes_from(tiny_params, scene_assets, tmp_path):
    """A real SIGTERM between validations: the stage saves a checkpoint at the episode's end and exits 130 with
    one line; the re-run continues from that step, not from the last validation."""
    steps = 160
    params = dataclasses.replace(tiny_params, pretrain=dataclasses.replace(tiny_params.pretrain, steps=steps, eval_every=steps))
    params_file = tmp_path / "params.json"
    params_file.write_text(json.dumps(dataclasses.asdict(params)))
    script = f"""
import json, sys
from pathlib import Path
from dqpipe.cli import exit_status
from dqpipe.config import params_from_dict
from dqpipe.learn.train import RunPaths, TrainingRun
params = params_from_dict(json.loads(Path({str(params_file)!r}).read_text()))
sys.exit(exit_status(lambda: TrainingRun(params, "pretrain", RunPaths(Path({str(tmp_path / 'run')!r}), Path({str(tmp_path / 'metrics')!r})),
            scene_dir=Path({str(scene_assets.scene_dir)!r}), objects_manifest=Path({str(scene_assets.objects_manifest)!r}),
            progress_bar=False).run()))
"""
    work = TrainingRun(params, "pretrain", RunPaths(tmp_path / "run", tmp_path / "metrics"), scene_dir=scene_assets.scene_dir,
                       objects_manifest=scene_assets.objects_manifest).work_dir
    learning = work / "run" / "tb"  # SB3's logger starts with the training loop

    def logged_bytes() -> int:
        return sum(path.stat().st_size for path in learning.rglob("events.out.tfevents.*"))

    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    started = 0
    # SB3 logs after every 4th episode (off-policy learn's log_interval): its first log grows the events file. The
    # stop then comes some episodes in, far before the run's end (and its validation) on a machine of any speed.
    while process.poll() is None and time.monotonic() < deadline and not (started and logged_bytes() > started):
        started = started or logged_bytes()
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    out, err = process.communicate(timeout=120)
    assert process.returncode == 130, err[-2000:]
    assert not (tmp_path / "run").exists()  # an unfinished run is not an output
    state = json.loads((work / "run" / "checkpoint" / "state.json").read_text())
    stopped_at = state["steps"]
    assert 0 < stopped_at < steps and stopped_at % params.env.max_steps == 0, stopped_at
    assert err.strip().splitlines()[-1] == (f"stopped: pretrain stopped by SIGTERM at step {stopped_at} of {steps}, its "
                                            "checkpoint saved: re-run the stage to continue")
    logged = [int(row["step"]) for row in csv.DictReader((work / "metrics" / "episodes.csv").open())]
    assert logged and logged[-1] == stopped_at  # the episodes up to the stop are logged, none after it
    finished = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert f"resuming from the checkpoint at step {stopped_at}" in finished.stdout
    summary = json.loads((tmp_path / "metrics" / "summary.json").read_text())
    assert summary["steps"] >= steps and summary["resumed_from_step"] == stopped_at
    logged = [int(row["step"]) for row in csv.DictReader((tmp_path / "metrics" / "episodes.csv").open())]
    assert logged == sorted(set(logged)) and logged[-1] >= steps


def test_an_unfinished_run_resumes_whatever_the_worker_count(tiny_params):
    """The worker count changes no frame and no row, so it is not part of the run's fingerprint: a run cut short
    with one setting resumes with another (its posed scenes, cached under the fingerprint, are the same bytes).
    Regression: as ``evaluate.workers`` it sat inside the evaluate section the fingerprint hashes."""
    assert fingerprint(tiny_params, "pretrain", None) == fingerprint(dataclasses.replace(tiny_params, workers=3),
                                                                      "pretrain", None)
    other_seed = dataclasses.replace(tiny_params, seed=tiny_params.seed + 1)
    assert fingerprint(other_seed, "pretrain", None) != fingerprint(tiny_params, "pretrain", None)


def test_the_fingerprint_follows_every_param_and_input_that_shapes_the_run(tiny_params, tmp_path):
    """An unfinished run resumes only under the same inputs. Regressions: the fingerprint left out ``reward_form``
    (a killed eq9 run resumed under the progress form) and the data the stage reads (a rebuilt scene or rebuilt
    objects resumed a run trained on the old ones); it also hashed the evaluation's own settings, so a changed
    ``evaluate.episodes`` started a training run again for nothing."""
    scene, manifest = tmp_path / "scene", tmp_path / "objects.json"
    (scene / "meshes").mkdir(parents=True)
    (scene / "meshes" / "table.obj").write_text("v 0 0 0\n")
    manifest.write_text("{}")
    data = (scene, manifest)

    def of(params, data=data):
        return fingerprint(params, "pretrain", None, data=data)

    base = of(tiny_params)
    other_form = "progress" if tiny_params.reward_form == "eq9" else "eq9"
    assert of(dataclasses.replace(tiny_params, reward_form=other_form)) != base
    assert of(dataclasses.replace(tiny_params, evaluate=dataclasses.replace(tiny_params.evaluate, episodes=7))) == base
    assert of(dataclasses.replace(tiny_params, finetune=dataclasses.replace(tiny_params.finetune, steps=99))) == base
    (scene / "meshes" / "table.obj").write_text("v 0 0 1\n")
    assert of(tiny_params) != base
    assert of(tiny_params, data=(scene, tmp_path / "missing.json")) != of(tiny_params)  # and no error: the stage names it


def _pretrain_stage_in_its_own_group(params, scene_assets, tmp_path) -> subprocess.Popen:
    """``stages/pretrain.py`` on ``params`` into ``tmp_path``, leading a process group of its own with Ctrl-C's
    default action, as in a terminal (a background job would ignore it): ``os.killpg`` reaches its workers too."""
    params_file = tmp_path / "params.yaml"
    params_file.write_text(json.dumps(dataclasses.asdict(params)))
    return subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve().parents[1] / "stages" / "pretrain.py"), "--params", str(params_file),
         "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest", str(scene_assets.objects_manifest),
         "--run-dir", str(tmp_path / "run"), "--metrics-dir", str(tmp_path / "metrics")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


@pytest.mark.slow
@pytest.mark.parametrize("signum, workers", [(signal.SIGINT, 2), (signal.SIGTERM, 1)])
def test_a_stop_while_the_posed_scenes_render_ends_the_stage_in_one_line(tiny_params, scene_assets, tmp_path, signum,
                                                                        workers):
    """A stop before the first step ends the stage within a chunk of scenes, exit 130, one line, no process left:
    a Ctrl-C (to the process group, workers included: they end at once) while 2 workers render, or a SIGTERM (to
    the stage alone) while it renders them itself. Regressions: the training's stop handler kept the stage waiting
    on the ended workers, and it died of a BrokenProcessPool traceback; a SIGTERM let the rendering (10 min at the
    learning profile's budget) and a first episode run before the stage stopped; the handler's first line promised a
    checkpoint at the episode's end."""
    sac = dataclasses.replace(tiny_params.sac, encoder="aux_only", aux_snapshots=4000, aux_snapshot_frames=2)
    stage = _pretrain_stage_in_its_own_group(dataclasses.replace(tiny_params, sac=sac, workers=workers), scene_assets,
                                             tmp_path)
    deadline = time.monotonic() + 120
    started = 4 if workers > 1 else 1  # the stage (with its fork server and its two workers)
    while not ((tmp_path / ".run.work").exists() and len(group_processes(stage.pid)) >= started) \
            and stage.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.5)
    try:
        if signum == signal.SIGINT:
            os.killpg(stage.pid, signum)
        else:
            stage.send_signal(signum)
        out, err = stage.communicate(timeout=60)
    finally:
        if stage.poll() is None:  # a stage that did not stop: no process of it outlives the test
            os.killpg(stage.pid, signal.SIGKILL)
    assert stage.returncode == 130, err[-2000:]
    lines = [line for line in err.splitlines() if not line.startswith("pybullet build time")]
    assert lines == [f"stopped: pretrain stopped by {signum.name} while rendering its posed scenes, before its first "
                     "step: re-run the stage to start it"], err[-2000:]
    # What the stop handler says at once fits the moment (it said "at the end of this episode, after a checkpoint").
    assert f"pretrain: {signum.name}: stopping within this chunk of posed scenes (before the first step: nothing to " \
           "checkpoint)" in out, out[-2000:]
    assert not (tmp_path / "run").exists() and not (tmp_path / "metrics").exists()
    assert wait_until_group_ends(stage.pid) == []  # no worker, no fork server


def test_a_validation_round_is_the_same_for_any_worker_count_and_torch_threads(tiny_params, scene_assets, tmp_path):
    """A validation round runs as the evaluation runs an agent's: each episode in an env of its own, ``workers``
    processes at once, the agent acting with one torch thread. One worker and one torch thread give the figures
    that two workers and two torch threads give."""
    params = dataclasses.replace(tiny_params, pretrain=dataclasses.replace(tiny_params.pretrain, eval_episodes=4))
    training = TrainingRun(params, "pretrain", RunPaths(tmp_path / "run", tmp_path / "metrics"),
                           scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest,
                           progress_bar=False)
    threads = torch.get_num_threads()
    try:
        training.prepare()
        alone = training.validate(0)
        training.params = dataclasses.replace(params, workers=2)
        torch.set_num_threads(2)
        assert training.validate(0) == alone
    finally:
        training.release()
        torch.set_num_threads(threads)
    assert alone["step"] == 0 and 0.0 <= alone["success_pose"] <= 1.0 and alone["linear_error_m"] > 0


@pytest.mark.slow
def test_a_ctrl_c_while_workers_validate_still_ends_in_a_checkpoint(tiny_params, scene_assets, tmp_path):
    """A Ctrl-C (to the process group) while 2 workers run a validation round ends them at once; the round runs
    again in the stage's process, its checkpoint is written, and the stage stops at that episode's end with one line,
    no process left. Without that the stage died of the workers' BrokenProcessPool and lost the steps since its last
    checkpoint; a stop asked for during a round waited for the next episode's end at a rollout's end."""
    # 20 episodes: a round of several seconds in 2 workers, long enough for the Ctrl-C to land in it; the round then
    # runs again in the stage's process, so each episode more costs its time twice.
    pretrain = dataclasses.replace(tiny_params.pretrain, steps=48, eval_every=24, eval_episodes=20)
    stage = _pretrain_stage_in_its_own_group(dataclasses.replace(tiny_params, pretrain=pretrain, workers=2),
                                             scene_assets, tmp_path)
    deadline = time.monotonic() + 180
    while not (list((tmp_path / ".run.work").glob("*/validation_model.zip")) and len(group_processes(stage.pid)) >= 4) \
            and stage.poll() is None and time.monotonic() < deadline:  # the stage, its fork server and 2 workers
        time.sleep(0.05)
    time.sleep(0.5)
    try:
        os.killpg(stage.pid, signal.SIGINT)
        out, err = stage.communicate(timeout=120)
    finally:
        if stage.poll() is None:
            os.killpg(stage.pid, signal.SIGKILL)
    assert stage.returncode == 130, err[-2000:]
    assert "pretrain: SIGINT ended the validation's worker processes: running its episodes in this process" in out, out[-2000:]
    work = next((tmp_path / ".run.work").iterdir())
    # Step 24 ends an episode and a rollout: the stop asked for during the round lands right after its checkpoint.
    state = json.loads((work / "run" / "checkpoint" / "state.json").read_text())
    assert (state["steps"], state["last_validated"]) == (24, 24), state
    assert [int(row["step"]) for row in csv.DictReader((work / "metrics" / "validation.csv").open())] == [24]
    lines = [line for line in err.splitlines() if not line.startswith("pybullet build time")]
    assert lines == ["stopped: pretrain stopped by SIGINT at step 24 of 48, its checkpoint saved: re-run the stage to "
                     "continue"], err[-2000:]
    assert wait_until_group_ends(stage.pid) == []


def _parameters(model) -> dict:
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


@pytest.mark.parametrize("overlap", [False, True])
def test_resumed_run_makes_the_same_next_update_as_the_uninterrupted_one(tiny_params, scene_assets, tmp_path, overlap):
    """Networks, optimizers, the entropy coefficient, the replay buffer and the RNGs all come back (with
    overlapped updates too: the owed update then runs in the background, as it did in the live run)."""
    from stable_baselines3.common.logger import configure

    params = dataclasses.replace(tiny_params, pretrain=dataclasses.replace(tiny_params.pretrain, steps=24, eval_every=24),
                                 sac=dataclasses.replace(tiny_params.sac, overlap=overlap))
    paths = RunPaths(tmp_path / "models" / "pretrain", tmp_path / "metrics" / "pretrain")
    live = TrainingRun(params, "pretrain", paths, scene_dir=scene_assets.scene_dir,
                       objects_manifest=scene_assets.objects_manifest, progress_bar=False)
    live._publish = lambda: None  # keep its work folder, as a run killed right after its last update would
    live.run()  # ends with the checkpoint at step 24
    resumed = TrainingRun(params, "pretrain", paths, scene_dir=scene_assets.scene_dir,
                          objects_manifest=scene_assets.objects_manifest, progress_bar=False)
    assert resumed.prepare() == 24 and resumed.resumed
    resumed.release()
    # The live run made one update after its checkpoint (SB3 updates after the rollout the checkpoint
    # was taken in); the resumed run owes it and makes it before collecting anything.
    assert resumed.model.pending_updates == 1
    resumed.model.set_logger(configure(None, []))
    resumed.model.apply_pending_updates()
    resumed.model.synchronize()
    assert resumed.model.behaviour_generator.get_state().equal(live.model.behaviour_generator.get_state())
    assert resumed.model.log_ent_coef.item() == live.model.log_ent_coef.item() != 0.0  # α restored, not reset to 1
    live_parameters, resumed_parameters = _parameters(live.model), _parameters(resumed.model)
    for key in live_parameters:
        assert torch.equal(live_parameters[key], resumed_parameters[key]), key


def _killed_after_checkpoint(training: TrainingRun, at_step: int) -> None:
    """Run ``training`` until its checkpoint at ``at_step``, then die as a kill right after it would."""
    checkpoint = training.checkpoint

    def checkpoint_then_die(step, update_pending=False):
        checkpoint(step, update_pending)
        if step == at_step:
            raise KeyboardInterrupt

    training.checkpoint = checkpoint_then_die
    with pytest.raises(KeyboardInterrupt):
        training.run()
    assert training.last_checkpoint == at_step


def test_a_run_resumed_from_the_checkpoint_of_its_last_step_ends_as_the_uninterrupted_one(tiny_params, scene_assets,
                                                                                           tmp_path):
    """The last validation falls on the last rollout (48 steps, validated every 24, train_freq 3): its checkpoint owes
    the update SB3 makes after it. Regression: a run killed after that checkpoint resumed with nothing left to
    learn, skipped that update, and published final weights one update short of the uninterrupted run's."""
    assert tiny_params.pretrain.steps % tiny_params.pretrain.eval_every == 0
    assert tiny_params.pretrain.steps % tiny_params.sac.train_freq == 0
    whole, whole_paths = run(tiny_params, "pretrain", tmp_path / "whole", scene_assets)
    paths = RunPaths(tmp_path / "cut" / "models" / "pretrain", tmp_path / "cut" / "metrics" / "pretrain")

    def training():
        return TrainingRun(tiny_params, "pretrain", paths, scene_dir=scene_assets.scene_dir,
                           objects_manifest=scene_assets.objects_manifest, progress_bar=False)

    _killed_after_checkpoint(training(), at_step=tiny_params.pretrain.steps)
    resumed = training().run()
    assert resumed["resumed_from_step"] == tiny_params.pretrain.steps
    final = [ImageSAC.load(str(p.run_dir / "final_model.zip"), device="cpu") for p in (whole_paths, paths)]
    live, cut = (_parameters(model) for model in final)
    assert all(torch.equal(live[key], cut[key]) for key in live)


@pytest.mark.slow
def test_a_run_is_the_same_whatever_the_worker_count_of_its_validation_rounds(tiny_params, scene_assets, tmp_path):
    """``workers`` is no stage's dependency and not in the fingerprint, since no result depends on it. Regression: with
    one worker the validation round loaded the agent in the training process, SB3's load reseeded the global
    generators, and the training after each round (episodes, weights) differed from a run with two workers."""
    outputs = []
    for workers in (1, 2):
        _, paths = run(dataclasses.replace(tiny_params, workers=workers), "pretrain", tmp_path / f"workers{workers}",
                       scene_assets)
        outputs.append(((paths.metrics_dir / "episodes.csv").read_text(),
                        _parameters(ImageSAC.load(str(paths.run_dir / "final_model.zip"), device="cpu"))))
    (episodes_one, weights_one), (episodes_two, weights_two) = outputs
    assert episodes_one == episodes_two
    assert all(torch.equal(weights_one[key], weights_two[key]) for key in weights_one)


def test_fine_tuning_draws_other_episodes_than_pre_training_on_the_same_objects(tiny_params, scene_assets):
    """Each stage seeds its agent and env from ``stage_seed``: pre-training from the run's seed, fine-tuning from one
    derived from it. Regression: both took the seed, so with the same objects (profiles/learn.yaml) fine-tuning's
    episodes were pre-training's first ones again, object, spawn and yaw alike."""
    from dqpipe.env import ReachEnv
    from dqpipe.learn.train import stage_seed

    assert stage_seed(tiny_params.seed, "pretrain") == tiny_params.seed
    assert stage_seed(tiny_params.seed, "finetune") not in (tiny_params.seed, stage_seed(tiny_params.seed + 1, "finetune"))
    env = ReachEnv(params=tiny_params, scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest)
    try:
        def first_episodes(stage):  # where each of the first five episodes puts the target
            _, info = env.reset(seed=stage_seed(tiny_params.seed, stage))
            targets = [tuple(info["target_position"])]
            for _ in range(4):
                targets.append(tuple(env.reset()[1]["target_position"]))
            return targets
        assert first_episodes("pretrain") == first_episodes("pretrain")
        assert first_episodes("pretrain") != first_episodes("finetune")
    finally:
        env.close()


def test_resumed_run_continues_the_training_episodes_and_warmup_actions_of_the_interrupted_one(
        tiny_params, scene_assets, tmp_path, monkeypatch):
    """A run killed right after its checkpoint (mid-episode, inside the random warm-up) and resumed draws the same
    training episodes and takes the same warm-up actions, step for step, as the uninterrupted run: the episode in
    progress at the checkpoint is replayed from its draws and actions, then the run goes on. Before 2026-12-18 a
    resume drew the seed's first episodes and actions again (every session of a long run repeated the first
    session's episodes); until 2026-12-19 it started the interrupted episode over, losing its first steps."""
    import dqpipe.env

    draws, actions = [], []
    sample_episode = dqpipe.env.sample_episode
    monkeypatch.setattr(dqpipe.env, "sample_episode", lambda *a, **k: draws.append(sample_episode(*a, **k)) or draws[-1])
    step = dqpipe.env.ReachEnv.step
    def training_step(env, action):  # the validation env's episodes are given, not drawn: not recorded
        if env.episode_draw_state is not None:
            actions.append(np.array(action))
        return step(env, action)

    monkeypatch.setattr(dqpipe.env.ReachEnv, "step", training_step)
    # 6 episodes of 8 steps, all random warm-up; the validation flagged at step 20 checkpoints at the rollout's
    # end (step 21, train_freq 3), five steps into episode 3.
    params = dataclasses.replace(
        tiny_params, objects=dataclasses.replace(tiny_params.objects, pretrain=tiny_params.objects.train),
        sac=dataclasses.replace(tiny_params.sac, learning_starts=48),
        pretrain=dataclasses.replace(tiny_params.pretrain, steps=48, eval_every=20))

    def training(root):
        return TrainingRun(params, "pretrain", RunPaths(root / "models" / "pretrain", root / "metrics" / "pretrain"),
                           scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest, progress_bar=False)

    training(tmp_path / "uninterrupted").run()
    uninterrupted_draws, uninterrupted_actions = draws[:], actions[:]
    assert len(uninterrupted_draws) == 7 and len(uninterrupted_actions) == 48  # 6 episodes and the reset after the last
    draws.clear(), actions.clear()

    _killed_after_checkpoint(training(tmp_path / "resumed"), at_step=21)
    assert len(draws) == 3 and len(actions) == 21
    resumed = training(tmp_path / "resumed")
    summary = resumed.run()
    assert summary["resumed_from_step"] == 21 and summary["steps"] == 48
    # Episode 3 is drawn again and stepped with its first five actions, then steps 22-48 follow.
    assert draws == uninterrupted_draws[:3] + uninterrupted_draws[2:7]
    np.testing.assert_array_equal(np.array(actions), np.array(uninterrupted_actions[:21] + uninterrupted_actions[16:]))
    episodes = lambda root: (root / "metrics" / "pretrain" / "episodes.csv").read_bytes()  # noqa: E731
    assert episodes(tmp_path / "resumed") == episodes(tmp_path / "uninterrupted")


@pytest.mark.parametrize("stage, overlap", [("pretrain", False), ("pretrain", True), ("finetune", False)])
def test_a_run_resumed_mid_episode_ends_bit_for_bit_as_the_uninterrupted_one(tiny_params, scene_assets, tmp_path, stage,
                                                                            overlap):
    """Killed right after a checkpoint taken five steps into an episode, past the warm-up, and resumed: the same
    episodes, validations and final weights as the run never interrupted (with overlapped updates too, and in
    fine-tuning, which starts from the pre-trained agent and its replay buffer)."""
    section = dataclasses.replace(getattr(tiny_params, stage), steps=48, eval_every=20)
    params = dataclasses.replace(tiny_params, sac=dataclasses.replace(tiny_params.sac, overlap=overlap), **{stage: section})
    inputs = {}
    if stage == "finetune":
        _, pretrained = run(tiny_params, "pretrain", tmp_path / "pretrained", scene_assets)
        init_model, init_replay_buffer = pretrained_inputs(pretrained.run_dir, keep_replay_buffer=True)
        inputs = {"init_model": init_model, "init_replay_buffer": init_replay_buffer}

    def training(root):
        return TrainingRun(params, stage, RunPaths(root / "models" / stage, root / "metrics" / stage),
                           scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest,
                           progress_bar=False, **inputs)

    training(tmp_path / "uninterrupted").run()
    _killed_after_checkpoint(training(tmp_path / "resumed"), at_step=21)  # past the warm-up (16 or 8 steps)
    assert training(tmp_path / "resumed").run()["resumed_from_step"] == 21
    for name in ("episodes.csv", "validation.csv"):
        resumed, uninterrupted = (tmp_path / root / "metrics" / stage / name for root in ("resumed", "uninterrupted"))
        assert resumed.read_bytes() == uninterrupted.read_bytes(), name  # bytes: the line ends too
    weights = [ImageSAC.load(tmp_path / root / "models" / stage / "final_model.zip", device="cpu").policy.state_dict()
               for root in ("resumed", "uninterrupted")]
    for key in weights[1]:
        assert torch.equal(weights[0][key], weights[1][key]), key


def test_finetuning_starts_from_the_pretrained_state_without_a_random_warmup(tiny_params, scene_assets, tmp_path):
    _, paths = run(tiny_params, "pretrain", tmp_path, scene_assets)
    init_model, _ = pretrained_inputs(paths.run_dir, keep_replay_buffer=False)
    pretrained = ImageSAC.load(init_model, device="cpu")
    finetune = TrainingRun(tiny_params, "finetune", RunPaths(tmp_path / "models" / "finetune", tmp_path / "metrics" / "finetune"),
                           scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest,
                           init_model=init_model, progress_bar=False)
    finetune.prepare()
    model = finetune.model
    assert model.log_ent_coef.item() == pretrained.log_ent_coef.item() != 0.0
    assert model.warmup == "policy" and model.learning_starts == tiny_params.finetune.warmup_steps
    for key, value in pretrained.policy.state_dict().items():
        assert torch.equal(model.policy.state_dict()[key], value), key
    expected = pretrained.critic.optimizer.state_dict()["state"]
    restored = model.critic.optimizer.state_dict()["state"]
    assert expected and all(torch.equal(expected[i]["exp_avg"], restored[i]["exp_avg"]) for i in expected)


def test_finetuning_can_warm_up_on_oracle_demonstrations_of_the_new_objects(tiny_params, scene_assets, tmp_path):
    """``finetune.warmup: oracle``: the first ``warmup_steps`` transitions of fine-tuning are the noisy
    oracle's, so the buffer starts with demonstrations of the fine-tuning objects."""
    _, paths = run(tiny_params, "pretrain", tmp_path, scene_assets)
    init_model, _ = pretrained_inputs(paths.run_dir, keep_replay_buffer=False)
    params = dataclasses.replace(tiny_params, finetune=dataclasses.replace(tiny_params.finetune, warmup="oracle", warmup_steps=16))
    finetune = TrainingRun(params, "finetune", RunPaths(tmp_path / "models" / "finetune", tmp_path / "metrics" / "finetune"),
                           scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest,
                           init_model=init_model, progress_bar=False)
    finetune.prepare()
    model = finetune.model
    assert model.warmup == "oracle" and model.learning_starts == 16
    model.learn(total_timesteps=16)
    buffer = model.replay_buffer
    starts = np.flatnonzero(buffer.has_transition)[:16]  # the warm-up's transitions (SB3 may collect a few more)
    assert len(starts) == 16
    tcp, target = buffer.observations["tcp"][starts, :2], buffer.observations["target"][starts, :2]
    towards, moved = target - tcp, buffer.actions[starts].reshape(16, -1)[:, :2]
    far = np.linalg.norm(towards, axis=1) > 0.02  # the oracle first closes the horizontal error
    cosine = (towards * moved).sum(axis=1) / (np.linalg.norm(towards, axis=1) * np.linalg.norm(moved, axis=1) + 1e-9)
    # Uniform random actions would point within 60 degrees of the target in about a third of the steps.
    assert far.sum() >= 4 and (cosine[far] > 0.5).mean() >= 0.8


def test_a_kill_while_a_checkpoint_is_written_keeps_the_last_one_to_resume(tiny_params, scene_assets, tmp_path,
                                                                           monkeypatch):
    """Writing the replay buffer takes seconds at the full budget. The checkpoint was rewritten in place, its state
    file deleted first: a kill then left no checkpoint, and the re-run started the whole stage over."""
    paths = RunPaths(tmp_path / "models" / "pretrain", tmp_path / "metrics" / "pretrain")
    first = TrainingRun(tiny_params, "pretrain", paths, scene_dir=scene_assets.scene_dir,
                        objects_manifest=scene_assets.objects_manifest, progress_bar=False)
    first.stop_signal = "SIGTERM"  # stops at its first episode's end, with a checkpoint
    with pytest.raises(RunStopped):
        first.run()
    _, stopped_at = latest_checkpoint(first.paths.checkpoint_dir)
    stopped_at = stopped_at["steps"]

    class Killed(BaseException):
        pass

    def killed_while_writing(model, path):
        Path(path).write_bytes(b"half")
        raise Killed

    # The resumed run is killed in its next checkpoint (the validation at step 24 or the last one).
    monkeypatch.setattr(ImageSAC, "save_replay_buffer", killed_while_writing)
    with pytest.raises(Killed):
        run(tiny_params, "pretrain", tmp_path, scene_assets)
    monkeypatch.undo()
    folder, state = latest_checkpoint(first.paths.checkpoint_dir)
    assert state["steps"] == stopped_at and (folder / "replay_buffer.pkl").stat().st_size > len(b"half")
    summary, _ = run(tiny_params, "pretrain", tmp_path, scene_assets)
    assert summary["resumed_from_step"] == stopped_at and summary["steps"] >= tiny_params.pretrain.steps


def test_runs_of_other_params_leave_an_unfinished_run_to_resume(tiny_params, scene_assets, tmp_path, capsys):
    """One mistyped -S never costs another run's training: an unfinished run keeps its own work folder while
    runs of other params come and go (a memory-guard failure touches nothing), and resumes after them."""
    params = dataclasses.replace(tiny_params, pretrain=dataclasses.replace(tiny_params.pretrain, steps=48, eval_every=48))
    # The first rollout to end with an episode: SB3 collects train_freq steps at a time.
    stop = math.lcm(params.sac.train_freq, params.env.max_steps)
    paths = RunPaths(tmp_path / "models" / "pretrain", tmp_path / "metrics" / "pretrain")
    first = TrainingRun(params, "pretrain", paths, scene_dir=scene_assets.scene_dir,
                        objects_manifest=scene_assets.objects_manifest, progress_bar=False)
    first.stop_signal = "SIGTERM"  # as if sent: it stops at its first episode's end, after a checkpoint
    with pytest.raises(RunStopped, match=f"stopped by SIGTERM at step {stop} of 48"):
        first.run()
    state = (first.paths.checkpoint_dir / "state.json").read_text()
    huge = dataclasses.replace(params, seed=params.seed + 1, sac=dataclasses.replace(params.sac, buffer_size=10**9))
    with pytest.raises(ConfigError):
        run(huge, "pretrain", tmp_path, scene_assets)
    other = dataclasses.replace(params, seed=params.seed + 1)
    run(other, "pretrain", tmp_path, scene_assets)
    assert "1 other unfinished run(s)" in capsys.readouterr().out
    assert json.loads((paths.metrics_dir / "summary.json").read_text())["resumed_from_step"] == 0
    assert (first.paths.checkpoint_dir / "state.json").read_text() == state
    # Another process on the same run is refused while the first holds it.
    holder = TrainingRun(params, "pretrain", paths, scene_dir=scene_assets.scene_dir,
                         objects_manifest=scene_assets.objects_manifest, progress_bar=False)
    holder.prepare()
    with pytest.raises(DqpipeError, match="another process is running this same pretrain run"):
        run(params, "pretrain", tmp_path, scene_assets)
    holder.release()
    summary, _ = run(params, "pretrain", tmp_path, scene_assets)
    assert summary["resumed_from_step"] == stop and summary["steps"] >= 48
    assert not first.work_dir.exists() and not first.work_dir.parent.exists()  # the last unfinished run went


@pytest.mark.parametrize("offset_rad, symmetric_target", [(0.0, "home"), (1.2, "home"), (1.2, "nearest")])
def test_oracle_warmup_aims_at_the_target_turned_by_a_yaw_offset(small_params, scene_assets, offset_rad, symmetric_target):
    """sac.warmup_yaw_offset_rad: the demonstrations end at the target's orientation without it, and with it at
    errors spread up to the offset (their gripper's yaw tells no longer the target's). The offset turns the home
    target, fixed for the episode: a target chosen nearest the TCP (the can's follows its yaw) would move on as
    the TCP turns."""
    import gymnasium as gym
    from scipy.spatial.transform import Rotation

    from dqpipe.env import ReachEnv
    from dqpipe.learn.agent import make_agent

    class FinalAngles(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.final_angles = []

        def step(self, action):
            observation, reward, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                home_target = Rotation.from_quat(self.env.unwrapped.home_target_quat_xyzw)
                self.final_angles.append((Rotation.from_quat(info["tcp_quaternion_xyzw"]).inv() * home_target).magnitude())
            return observation, reward, terminated, truncated, info

    env = FinalAngles(ReachEnv(params=small_params, object_ids=scene_assets.object_ids, scene_dir=scene_assets.scene_dir,
                               objects_manifest=scene_assets.objects_manifest, privileged=True, max_steps=25,
                               symmetric_target=symmetric_target))
    sac = dataclasses.replace(small_params.sac, warmup="oracle", warmup_noise=0.0, warmup_yaw_offset_rad=offset_rad,
                              learning_starts=150, buffer_size=200, batch_size=8, torch_threads=1)
    make_agent(env, sac, seed=3).learn(150)
    angles = np.array(env.final_angles)
    assert len(angles) >= 5
    if offset_rad == 0.0:
        assert angles.max() < 0.05, angles
    else:
        assert angles.mean() > 0.2 and angles.max() < offset_rad + 0.05, angles


def test_a_run_with_snapshots_trains_its_aux_head_on_the_stage_s_posed_scenes(tiny_params, scene_assets, tmp_path, capsys):
    """sac.aux_snapshots: each stage collects its posed scenes of its objects (the same again on a resume)
    before its first step, and every update's aux loss uses them."""
    sac = dataclasses.replace(tiny_params.sac, encoder="aux_only", aux_snapshots=3, aux_snapshot_frames=2)
    params = dataclasses.replace(tiny_params, sac=sac)
    paths = RunPaths(tmp_path / "models" / "pretrain", tmp_path / "metrics" / "pretrain")
    training = TrainingRun(params, "pretrain", paths, scene_dir=scene_assets.scene_dir,
                           objects_manifest=scene_assets.objects_manifest, progress_bar=False)
    training.run()
    snapshots = training.model.aux_snapshots
    assert 4 <= len(snapshots) <= 6 and "posed frames of 3 scenes" in capsys.readouterr().out
    assert set(snapshots.object_index) <= set(range(len(params.objects.pretrain)))
    assert not training.snapshot_cache.exists()  # a finished stage keeps no posed scenes for DVC to store
    again = TrainingRun(params, "pretrain", paths, scene_dir=scene_assets.scene_dir,
                        objects_manifest=scene_assets.objects_manifest, progress_bar=False)
    again.prepare()
    again.release()
    assert "rendered" in capsys.readouterr().out and again.snapshot_cache.exists()
    assert torch.equal(again.model.aux_snapshots.images, snapshots.images)
    assert torch.equal(again.model.aux_snapshots.target, snapshots.target)
    # A session killed before its first checkpoint left the scenes: the next one reads them, renders nothing.
    cached = TrainingRun(params, "pretrain", paths, scene_dir=scene_assets.scene_dir,
                         objects_manifest=scene_assets.objects_manifest, progress_bar=False)
    cached.prepare()
    cached.release()
    assert f"read from {cached.snapshot_cache}" in capsys.readouterr().out
    for field in ("images", "tcp", "target"):
        assert torch.equal(getattr(cached.model.aux_snapshots, field), getattr(snapshots, field)), field
    assert np.array_equal(cached.model.aux_snapshots.object_index, snapshots.object_index)
