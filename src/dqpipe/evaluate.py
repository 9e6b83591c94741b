"""Fixed episode lists: the agent beside its baselines (oracle, do nothing, blind) and its camera check; reach
errors and the manipulation task.

An episode list (``dqpipe.task.episode_list``) is drawn from ``evaluate.episode_seed`` alone,
so every agent, reward and training seed is measured on the very same (object, position, yaw)
draws. A *policy* here is any callable ``policy(observation, env) -> action``.

Per episode (errors between the TCP and the grasp target at the episode's end, base frame):
``linear_error_m`` (Euclidean), ``angle_error_rad`` (geodesic, [0, π]), ``euler_error_rad``
(the paper's Euler-norm), ``return``, ``length``, the episode's contact and IK-failure counts, success at each distance
threshold and at ``pose`` (20 mm and the angle threshold together); ``angle_error_equivalent_rad`` (to the
nearest grasp the object's footprint symmetry makes equivalent: a box grasped the other way round is no error)
and ``target_switch_margin_rad`` (how far the object's yaw is from one where the task's target jumps to another
equivalent yaw; NaN where it never does, and for every object under ``env.symmetric_target: nearest``); the final poses ``tcp_*`` and ``target_*`` (metres, quaternion
x y z w), from which any other error can be computed again; given ``grasp`` (``evaluate.grasp``) also the
manipulation outcome (``grasp_success`` ...).

Every evaluation episode runs in an env of its own, so a row depends on its policy and spec alone and the
episodes can run in any order, in ``workers`` processes at once (:class:`EpisodeJob`,
:class:`EpisodeRunner`, :mod:`dqpipe.workers`): the rows are the same for any number of workers.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import itertools
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from dqpipe.compute_record import package_versions
from dqpipe.config import SUCCESS_RADIUS_M, GraspParams, Params
from dqpipe.manipulation import grasp_and_carry_home
from dqpipe.stats import success_key, summarize, summarize_per_object, summarize_reach  # noqa: F401 (re-exported)
from dqpipe.task import EpisodeSpec, episode_list, equivalent_angle_error
from dqpipe.workers import job_executor, worker_count

Policy = Callable[[dict, object], np.ndarray]


def oracle_policy(observation, env) -> np.ndarray:
    """The scripted reference: steers with the true target pose."""
    return env.unwrapped.oracle_action()


def do_nothing_policy(observation, env) -> np.ndarray:
    """The floor: the zero action, so the TCP stays at home."""
    return np.zeros(env.action_space.shape, dtype=np.float32)


def fixed_pose_policy(position_m, quat_xyzw) -> Policy:
    """Blind: the oracle's controller steering to one fixed pose (base frame) in every episode; it
    reads the TCP pose only, never a camera or the target."""
    position_m, quat_xyzw = np.asarray(position_m, dtype=np.float64), np.asarray(quat_xyzw, dtype=np.float64)

    def act(observation, env):
        return env.unwrapped.oracle_action(position_m, quat_xyzw)

    return act


def best_fixed_pose(targets: Sequence[tuple[np.ndarray, np.ndarray]], iterations: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """The one pose nearest a sample of targets (base frame): the geometric median of the positions (the
    point of least mean distance, Weiszfeld's iteration) and the medoid of the orientations (the sampled
    orientation of least mean geodesic angle to the others). Returns (position m, quat_xyzw)."""
    positions = np.array([p for p, _ in targets], dtype=np.float64)
    point = positions.mean(axis=0)
    for _ in range(iterations):
        distances = np.maximum(np.linalg.norm(positions - point, axis=1), 1e-12)
        point = (positions / distances[:, None]).sum(axis=0) / (1.0 / distances).sum()
    quats = np.array([q for _, q in targets], dtype=np.float64)
    cosines = np.clip(np.abs(quats @ quats.T), 0.0, 1.0)  # |<q_i, q_j>| = cos(angle / 2)
    medoid = int(np.argmin((2.0 * np.arccos(cosines)).mean(axis=1)))
    return point, quats[medoid]


def sample_targets(env, specs: Sequence[EpisodeSpec]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The grasp target of each episode (resets only, no steps)."""
    targets = []
    for spec in specs:
        _, info = env.reset(seed=0, options={"episode": spec})
        targets.append((info["target_position"], info["target_quaternion_xyzw"]))
    return targets


def blind_fixed_pose(params, *, scene_dir, objects_manifest) -> tuple[np.ndarray, np.ndarray]:
    """The blind baseline's pose (base frame; position m, quat_xyzw): the best fixed pose of
    ``evaluate.blind_episodes`` training-distribution episodes that are not the evaluation list."""
    from dqpipe.env import ReachEnv

    env = ReachEnv(reward=params.reward, object_ids=params.objects.train, params=params, scene_dir=scene_dir,
                   objects_manifest=objects_manifest, observation="state")
    try:
        specs = episode_list(params.evaluate.episode_seed + 2, params.evaluate.blind_episodes, params.objects.train,
                             params.scene.spawn_center_xy_m, params.scene.spawn_half_extent_m)
        return best_fixed_pose(sample_targets(env, specs))
    finally:
        env.close()


def recording(policy: Policy, frames: list) -> Policy:
    """``policy`` that also keeps each observation's images (for the camera check)."""

    def act(observation, env):
        frames.append(observation["images"])
        return policy(observation, env)

    return act


def with_images_of(policy: Policy, frames: Sequence[np.ndarray]) -> Policy:
    """``policy`` fed, at step t, the images another episode showed at step t (the last where it was
    shorter); every other input untouched."""
    steps = itertools.count()

    def act(observation, env):
        t = next(steps)
        return policy({**observation, "images": frames[min(t, len(frames) - 1)]}, env)

    return act


def agent_policy(model) -> Policy:
    """Deterministic actions from an SB3 model: the mean of the policy's distribution (as the paper)."""

    def act(observation, env):
        action, _ = model.predict(observation, deterministic=True)
        return action

    return act


def run_episode(env, policy: Policy, spec: EpisodeSpec, *, grasp: GraspParams | None = None,
                success_thresholds_m: Sequence[float] = (0.01, 0.02, 0.05), success_threshold_rad: float = 0.1) -> dict:
    """One deterministic reach episode on ``spec`` (then the manipulation task, if ``grasp`` gives its settings)."""
    observation, info = env.reset(seed=spec.reset_seed, options={"episode": spec})
    episode_return, length, terminated, truncated = 0.0, 0, False, False
    while not (terminated or truncated):
        observation, reward, terminated, truncated, info = env.step(policy(observation, env))
        episode_return += reward
        length += 1
    row = {
        "object_id": spec.object_id,
        "spawn_x_m": spec.position_xy_m[0],
        "spawn_y_m": spec.position_xy_m[1],
        "spawn_yaw_rad": spec.yaw_rad,
        "return": episode_return,
        "length": length,
        **info.get("episode_events", {}),
        "linear_error_m": info["linear_error_m"],
        "angle_error_rad": info["angle_error_rad"],
        "euler_error_rad": info["euler_error_rad"],
    }
    unwrapped = env.unwrapped
    symmetry = unwrapped.catalogue[spec.object_id].symmetry
    row["angle_error_equivalent_rad"] = equivalent_angle_error(info["tcp_quaternion_xyzw"], info["target_quaternion_xyzw"],
                                                               symmetry)
    row["target_switch_margin_rad"] = unwrapped.task.target_switch_margin()
    row.update(pose_columns("tcp", info["tcp_position"], info["tcp_quaternion_xyzw"]))
    row.update(pose_columns("target", info["target_position"], info["target_quaternion_xyzw"]))
    for threshold in success_thresholds_m:
        row[success_key(threshold)] = bool(info["linear_error_m"] < threshold)
    row["success_pose"] = bool(info["linear_error_m"] < SUCCESS_RADIUS_M and info["angle_error_rad"] < success_threshold_rad)
    if grasp is not None:
        outcome = grasp_and_carry_home(unwrapped.robot, unwrapped.world, unwrapped.task.object_body, grasp)
        row.update({f"grasp_{key}": value for key, value in outcome.items()})
    return row


def pose_columns(prefix: str, position_m, quat_xyzw) -> dict[str, float]:
    """A pose as episode-table columns: ``{prefix}_x_m`` … ``{prefix}_z_m``, ``{prefix}_qx`` … ``{prefix}_qw``."""
    return {**{f"{prefix}_{axis}_m": float(v) for axis, v in zip("xyz", position_m)},
            **{f"{prefix}_q{axis}": float(v) for axis, v in zip("xyzw", quat_xyzw)}}


def run_episodes(env, policy: Policy, specs: Sequence[EpisodeSpec], **kwargs) -> list[dict]:
    """``run_episode`` for each spec in ``env``, numbered in order (each in a world of its own: the env builds a
    new one after a stepped episode, so no row depends on the episodes before it)."""
    rows = []
    for index, spec in enumerate(specs):
        row = {"episode": index, **run_episode(env, policy, spec, **kwargs)}
        rows.append(row)
    return rows


def run_episode_alone(make_env: Callable[[], object], policy: Policy, spec: EpisodeSpec, **kwargs) -> dict:
    """``run_episode`` in an env of its own: ``make_env()``, closed after the episode."""
    env = make_env()
    try:
        return run_episode(env, policy, spec, **kwargs)
    finally:
        env.close()


def run_episodes_alone(make_env: Callable[[], object], policies: Policy | Sequence[Policy], specs: Sequence[EpisodeSpec],
                       **kwargs) -> list[dict]:
    """``run_episode`` for each spec in an env of its own (``make_env()``, closed after it), numbered in order;
    ``policies`` is one policy or one per spec.

    A row is a function of the policy and the spec alone, whatever ran before it: after a grasp PyBullet keeps
    state that no joint state shows (``benchmarks/episode_independence.py``), and the evaluation ran each episode
    in an env of its own (session 24) before the env started each episode after a stepped one in a new world
    (session 28). An env per episode also makes each one a job that any worker process can run.
    """
    policies = list(policies) if isinstance(policies, Sequence) else [policies] * len(specs)
    return [{"episode": index, **run_episode_alone(make_env, policy, spec, **kwargs)}
            for index, (policy, spec) in enumerate(zip(policies, specs, strict=True))]


WORKER_PRELOAD = ("dqpipe.evaluate", "dqpipe.env", "dqpipe.learn.agent", "torch._dynamo")
"""What a worker needs, imported once by the fork server before it forks them (``torch._dynamo``: torch imports it
at the first optimizer a loaded agent builds, about 1.4 s in each worker otherwise)."""
IMAGE_POLICIES = ("agent", "shuffled_images")
"""The policies that see the cameras; the others (``oracle``, ``do_nothing``, ``blind``) run on state-only envs."""


@dataclasses.dataclass(frozen=True)
class EvaluationSetup:
    """What any process needs to run one agent's evaluation episodes (picklable: a worker builds from it)."""

    params: Params
    model_path: Path
    scene_dir: Path
    objects_manifest: Path


@dataclasses.dataclass(frozen=True)
class EpisodeJob:
    """One evaluation episode: ``policy`` (agent | shuffled_images | oracle | do_nothing | blind) on ``spec``, in an
    env drawing from ``object_ids``. ``record``: also return the images the agent saw, step by step;
    ``images``: for ``shuffled_images``, the images another episode showed (uint8 (6, H, W) per step);
    ``pose``: for ``blind``, its fixed pose, base frame (position m, quaternion x y z w); ``grasp``: False for the
    reach alone (a training run's validation)."""

    policy: str
    object_ids: tuple[str, ...]
    spec: EpisodeSpec
    record: bool = False
    images: tuple[np.ndarray, ...] | None = None
    pose: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    grasp: bool = True


class EpisodeRunner:
    """Runs :class:`EpisodeJob`\\ s in this process, each in a fresh env, the agent's with one torch thread (its
    actions depend on its thread count); loads the agent at the first job that needs it. Returns
    ``(row, images or None)`` per job."""

    def __init__(self, setup: EvaluationSetup) -> None:
        self.setup = setup
        self._model = None

    def __getstate__(self) -> dict:  # a worker gets the setup, and loads the agent itself
        return {"setup": self.setup, "_model": None}

    def load_agent(self):
        """The agent (loaded once), on ``sac.device`` (``auto``: the CPU; one image at a time gains nothing from a
        GPU): a model that does not fit the params' cameras fails here, in one line."""
        if self._model is None:
            from dqpipe.learn.agent import load_agent

            params = self.setup.params
            self._model = load_agent(self.setup.model_path, params.scene.camera_resolution,
                                     device="cpu" if params.sac.device == "auto" else params.sac.device)
        return self._model

    def __call__(self, job: EpisodeJob) -> tuple[dict, list[np.ndarray] | None]:
        from dqpipe.env import ReachEnv

        setup, params = self.setup, self.setup.params
        frames: list[np.ndarray] | None = [] if job.record else None
        privileged = False  # a state env's observation holds the target anyway
        if job.policy in IMAGE_POLICIES:
            model = self.load_agent()
            policy = agent_policy(model)
            privileged = "target" in model.observation_space.spaces
            if job.policy == "shuffled_images":
                policy = with_images_of(policy, job.images)
            if frames is not None:
                policy = recording(policy, frames)
        elif job.policy == "blind":
            policy = fixed_pose_policy(*job.pose)
        else:
            policy = {"oracle": oracle_policy, "do_nothing": do_nothing_policy}[job.policy]

        def make_env():
            return ReachEnv(reward=params.reward, object_ids=job.object_ids, params=params, scene_dir=setup.scene_dir,
                            objects_manifest=setup.objects_manifest, privileged=privileged,
                            observation="images" if job.policy in IMAGE_POLICIES else "state")

        with one_torch_thread() if job.policy in IMAGE_POLICIES else contextlib.nullcontext():
            row = run_episode_alone(make_env, policy, job.spec, grasp=params.evaluate.grasp if job.grasp else None,
                                    success_thresholds_m=params.evaluate.success_thresholds_m,
                                    success_threshold_rad=params.evaluate.success_threshold_rad)
        return row, frames


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """torch computes with one thread inside (the thread count it had comes back after)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


class EpisodeCount:
    """Counts finished episodes and prints ``line`` (``{done}``, ``{minutes}``) at each tenth of ``total``: a long
    evaluation says how far it is."""

    def __init__(self, total: int, line: str) -> None:
        self.total, self.line, self.done = total, line, 0
        self.started = time.perf_counter()
        self._lock = threading.Lock()

    def one_done(self, _future=None) -> None:
        with self._lock:  # workers' results arrive on the pool's thread
            self.done += 1
            if self.done * 10 // self.total != (self.done - 1) * 10 // self.total:
                print(self.line.format(done=self.done, minutes=(time.perf_counter() - self.started) / 60), flush=True)


def evaluation_episodes(params, object_ids) -> list[EpisodeSpec]:
    """The fixed evaluation list of ``object_ids`` (``evaluate.episode_seed``): the same for every agent."""
    return episode_list(params.evaluate.episode_seed, params.evaluate.episodes, object_ids,
                        params.scene.spawn_center_xy_m, params.scene.spawn_half_extent_m)


def evaluate_agent(params, model_path, *, scene_dir, objects_manifest) -> tuple[dict, dict, list[dict]]:
    """The evaluate stage: the agent, its baselines and its camera check on the fixed episode lists.

    Policies, all on the same episodes: ``agent``; ``oracle`` (steers with the true target);
    ``do_nothing`` (stays at home); ``blind`` (drives to the best fixed pose of a separate sample of
    ``evaluate.blind_episodes`` training-distribution episodes, never looking); and, on the training
    objects, ``shuffled_images`` (the agent fed episode i+1's images in episode i, its TCP input untouched:
    an agent that uses its cameras gets clearly worse). Each episode in an env of its own, ``workers``
    at once.

    Returns ``(metrics, per_object, rows)``: ``metrics`` is ``eval.json``'s content (agent figures at the
    top level, the oracle's under ``oracle``, the others under ``baselines`` and ``ablation``, the
    held-out objects under ``held_out``: the headline numbers ``dvc exp show`` compares); ``per_object``
    the same figures for each object (``eval_per_object.json``); ``rows`` one dict per episode and policy
    (``eval_episodes.csv``).
    """
    from dqpipe.errors import AssetError

    model_path = Path(model_path)
    if not model_path.exists():
        raise AssetError(f"{model_path} not found: run `dvc repro finetune` first")
    started = time.perf_counter()
    splits = [("train", tuple(params.objects.train))]
    splits += [("held_out", tuple(params.objects.held_out))] if params.objects.held_out else []
    specs = {split: evaluation_episodes(params, object_ids) for split, object_ids in splits}
    runner = EpisodeRunner(EvaluationSetup(params, model_path, Path(scene_dir), Path(objects_manifest)))
    runner.load_agent()  # here, before any worker starts: a model that does not fit the params fails in one line
    blind_position, blind_quat = blind_fixed_pose(params, scene_dir=scene_dir, objects_manifest=objects_manifest)
    blind_pose = (tuple(blind_position.tolist()), tuple(blind_quat.tolist()))

    jobs = sum(len(split_specs) for split_specs in specs.values()) * 4 + len(specs["train"])
    futures: dict[tuple[str, str], list[concurrent.futures.Future]] = {}
    workers = worker_count(params.workers, jobs)
    progress = EpisodeCount(jobs, f"evaluate: {{done}}/{jobs} episodes ({workers} at a time), {{minutes:.1f}} min")
    with job_executor(runner, workers, preload=WORKER_PRELOAD) as submit_job:

        def submit(job: EpisodeJob) -> concurrent.futures.Future:
            future = submit_job(job)
            future.add_done_callback(progress.one_done)
            return future

        # The agent's first: the camera check replays the images of its training-object episodes.
        for name in ("agent", "oracle", "do_nothing", "blind"):
            for split, object_ids in splits:
                futures[split, name] = [
                    submit(EpisodeJob(name, object_ids, spec, record=(name, split) == ("agent", "train"),
                                      pose=blind_pose if name == "blind" else None)) for spec in specs[split]]
        train_ids, train_specs = splits[0][1], specs["train"]
        shown = [future.result()[1] for future in futures["train", "agent"]]
        futures["train", "shuffled_images"] = [  # episode i sees the images episode i + 1 showed
            submit(EpisodeJob("shuffled_images", train_ids, spec, images=tuple(shown[(i + 1) % len(train_specs)])))
            for i, spec in enumerate(train_specs)]
        results = {key: [{"episode": index, **future.result()[0]} for index, future in enumerate(key_futures)]
                   for key, key_futures in futures.items()}
    # Under "run", not top level: `dvc exp show` would otherwise qualify the params `reward` and `seed`
    # as `params.yaml:reward` to tell them from these, and `--keep reward` would no longer find them.
    metrics = {"episodes": params.evaluate.episodes, "episode_seed": params.evaluate.episode_seed,
               "run": {"reward": params.reward, "reward_form": params.reward_form, "encoder": params.sac.encoder,
                       "seed": params.seed, "model": model_path.as_posix()},
               # The simulator's version among them: the episodes' physics (training records its own).
               "packages": package_versions(),
               "blind_pose": {"position_m": blind_position.tolist(), "quat_xyzw": blind_quat.tolist()}}

    rows: list[dict] = []
    per_object: dict = {}
    for split, _ in splits:
        split_results = {name: results[split, name]
                         for name in ("agent", "shuffled_images", "oracle", "do_nothing", "blind") if (split, name) in results}
        for name, episode_rows in split_results.items():
            per_object.setdefault(split, {})[name] = summarize_per_object(episode_rows)
            rows.extend({"policy": name, "split": split, "episode_seed": params.evaluate.episode_seed, **r} for r in episode_rows)
        section = {
            **summarize(split_results["agent"]), "oracle": summarize(split_results["oracle"]),
            "baselines": {name: summarize(split_results[name]) for name in ("do_nothing", "blind")},
        }
        if "shuffled_images" in split_results:
            section["ablation"] = {"shuffled_images": summarize(split_results["shuffled_images"])}
        if split == "train":
            metrics.update(section)
        else:
            metrics["held_out"] = section
    metrics["wall_seconds"] = round(time.perf_counter() - started, 1)  # the run table's wall time includes it
    return metrics, per_object, rows
