"""Typed parameters, loaded from ``params.yaml`` and validated once, at the edge.

Every section of ``params.yaml`` maps to one frozen dataclass below. ``load_params`` turns the
YAML into a :class:`Params` and raises :class:`~dqpipe.errors.ConfigError` with a one-line
message naming the bad key and its valid values; nothing past this module re-checks them.
Units: metres, radians, kilograms, seconds.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml

from dqpipe.errors import ConfigError

REWARDS = ("dq", "euler", "euler_wrapped")
"""Pose-error representations (``reward``): the paper's comparison."""
REWARD_FORMS = ("eq9", "progress")
"""Reward forms (``reward_form``): the paper's Eq. 9, or potential-based progress."""
REWARD_LABELS = {"dq": "DQ", "euler": "Euler", "euler_wrapped": "Euler (wrapped)"}
REWARD_COLOURS = {"dq": "tab:blue", "euler": "tab:orange", "euler_wrapped": "tab:green"}
REWARD_FORM_LABELS = {"eq9": "Eq. 9", "progress": "progress"}
ENCODER_SIGNALS = ("critic", "aux", "aux_only", "state")
"""What shapes the actor's view (``sac.encoder``): see :class:`SacParams`."""
assert set(REWARD_LABELS) == set(REWARD_COLOURS) == set(REWARDS) and set(REWARD_FORM_LABELS) == set(REWARD_FORMS)


def _positive(value: float) -> str | None:
    return None if value > 0 else "must be > 0"


def _non_negative(value: float) -> str | None:
    return None if value >= 0 else "must be >= 0"


def _fraction(value: float) -> str | None:
    return None if 0 < value <= 1 else "must be > 0 and <= 1"


def _at_least_two(value: int) -> str | None:
    # The replay ring keeps a transition's next observation in the following slot (dqpipe.learn.buffer).
    return None if value >= 2 else "must be >= 2 (the replay ring needs a slot for the next observation)"


def _field_of_view(value: float) -> str | None:
    return None if 0 < value < 180 else "must be > 0 and < 180 (degrees: a pinhole camera's field of view)"


def _episodes_for_the_camera_check(value: int) -> str | None:
    # The camera check feeds episode i the images episode i + 1 showed (dqpipe.evaluate): one episode would be fed its own.
    return None if value >= 2 else "must be >= 2 (the camera check feeds each episode another episode's images)"


def _check(validator):
    """Field metadata that attaches a validator returning an error text or None."""
    return {"check": validator}


@dataclasses.dataclass(frozen=True)
class AssetsParams:
    """Where the fetch stage downloads from (``http(s)://`` or ``file://``)."""

    ycb_base_url: str
    robotiq_base_url: str
    robotiq_commit: str
    timeout_s: float = dataclasses.field(default=60.0, metadata=_check(_positive))
    objects: tuple[str, ...] = dataclasses.field(default=("all",), metadata={"one_or_list": True})
    """The YCB ids the fetch, convert and scene stages prepare: ``all`` (the catalogue,
    ``dqpipe/assets/ycb_objects.csv``) or a list; ``objects.*`` choose among them. Apart from ``objects`` so that a
    change of the training or held-out subset changes no prepared asset, and re-runs no pre-training."""

    def object_ids(self) -> tuple[str, ...]:
        """The ids to prepare, sorted (``all``: every id of the catalogue)."""
        from dqpipe.assets.catalogue import ycb_objects  # the catalogue is data of the assets layer

        return tuple(sorted(ycb_objects() if self.objects == ("all",) else set(self.objects)))


@dataclasses.dataclass(frozen=True)
class ObjectsParams:
    """YCB object ids: the pre-training object(s), the fine-tuning subset, the held-out set."""

    pretrain: tuple[str, ...] = dataclasses.field(metadata={"one_or_list": True})
    """One id (the paper's curriculum: one object, then the subset) or a list of ids; each also in ``train``."""
    train: tuple[str, ...]
    held_out: tuple[str, ...] = ()

    def all_ids(self) -> tuple[str, ...]:
        """Every id any stage needs, in a stable order without repeats."""
        return tuple(dict.fromkeys((*self.pretrain, *self.train, *self.held_out)))


@dataclasses.dataclass(frozen=True)
class ContactParams:
    """An object's contact properties (PyBullet's meanings: Coulomb and torsional/rolling friction coefficients,
    restitution), written into its URDF by the convert stage and used by its drop test."""

    lateral_friction: float = dataclasses.field(default=0.8, metadata=_check(_non_negative))
    rolling_friction: float = dataclasses.field(default=0.0, metadata=_check(_non_negative))
    spinning_friction: float = dataclasses.field(default=0.0, metadata=_check(_non_negative))
    restitution: float = dataclasses.field(default=0.0, metadata=_check(_non_negative))


@dataclasses.dataclass(frozen=True)
class ConvertParams:
    decomposition: Literal["vhacd", "coacd"]
    render_triangles: int = dataclasses.field(metadata=_check(_positive))
    vhacd_resolution: int = dataclasses.field(default=100000, metadata=_check(_positive))
    drop_seconds: float = dataclasses.field(default=1.5, metadata=_check(_positive))
    drop_height_m: float = dataclasses.field(default=0.02, metadata=_check(_non_negative))
    render_texture_px: int = dataclasses.field(default=0, metadata=_check(_non_negative))
    """The render texture's longer side at most, pixels (the scan's downsampled); 0 keeps the scan's own."""
    coacd_threshold: float = dataclasses.field(default=0.08, metadata=_check(_fraction))
    """``decomposition: coacd`` only: CoACD's concavity tolerance, relative to the object's size."""
    coacd_max_hulls: int = dataclasses.field(default=32, metadata=_check(_positive))
    """``decomposition: coacd`` only: the most convex hulls per object."""
    contact: ContactParams = ContactParams()
    """Every object's contact properties (a params file without them: the values every run so far used)."""


@dataclasses.dataclass(frozen=True)
class SceneParams:
    """Table, robot base and spawn region in the world frame (metres); cameras."""

    table_size_m: tuple[float, float, float]
    table_top_z_m: float
    robot_base_xyz_m: tuple[float, float, float]
    spawn_center_xy_m: tuple[float, float]
    spawn_half_extent_m: tuple[float, float] = dataclasses.field(metadata=_check(_non_negative))
    light_meshes: bool
    camera_resolution: int = dataclasses.field(metadata=_check(_positive))
    camera_fov_deg: float = dataclasses.field(metadata=_check(_field_of_view))
    """The square images' field of view, degrees (every camera; ``dqpipe.sim.cameras``)."""
    depth_near_m: float = dataclasses.field(default=0.05, metadata=_check(_positive))
    depth_far_m: float = dataclasses.field(default=2.0, metadata=_check(_positive))
    table_friction: float = dataclasses.field(default=1.0, metadata=_check(_non_negative))
    """The table top's Coulomb friction coefficient (PyBullet's lateralFriction)."""
    ground_z_m: float = 0.0
    """World z of the ground the table stands on (``dqpipe.sim.world.World.add_ground``): what an object that leaves
    the table lands on. Collision only: no camera sees it (a params file without it: 0)."""
    finger_pad_friction: float = dataclasses.field(default=1.0, metadata=_check(_non_negative))
    """The same for every link of the three fingers (with PyBullet's friction anchors: ``dqpipe.sim.gripper``)."""


@dataclasses.dataclass(frozen=True)
class EnvParams:
    max_steps: int = dataclasses.field(metadata=_check(_positive))
    action_space: Literal["pose", "position"]
    max_step_m: float = dataclasses.field(metadata=_check(_positive))
    max_step_rad: float = dataclasses.field(metadata=_check(_positive))
    physics_substeps: int = dataclasses.field(metadata=_check(_positive))
    home_tcp_xyz_m: tuple[float, float, float]
    home_tcp_yaw_rad: float
    home_joint_noise_rad: float = dataclasses.field(metadata=_check(_non_negative))
    grasp_depth_m: float = dataclasses.field(metadata=_check(_non_negative))
    min_tcp_height_m: float
    max_object_tilt_rad: float = dataclasses.field(metadata=_check(_positive))
    reach_object: Literal["static", "dynamic"]
    """``static``: the object cannot move while reaching (the authors' objects weighed 50 kg); its real
    mass is restored for the grasp. ``dynamic``: real mass throughout (knock-overs are counted)."""
    max_joint_step_rad: float = dataclasses.field(metadata=_check(_positive))
    """An IK solution moving any joint further than this in one step is refused like an IK failure."""
    workspace_low_xy_m: tuple[float, float]
    workspace_high_xy_m: tuple[float, float]
    max_tcp_height_m: float = dataclasses.field(metadata=_check(_positive))
    """Goals are clipped to this box (base frame, m); the floor is ``min_tcp_height_m``."""
    symmetric_target: Literal["home", "nearest"] = "home"
    """Which of a symmetric footprint's equivalent grasps is the target (``dqpipe.task``): ``home``, the one
    nearest the TCP's home yaw, fixed for the episode (it jumps by 2π/n where two are equally near); ``nearest``,
    the one nearest the TCP's orientation, chosen again after every step."""


@dataclasses.dataclass(frozen=True)
class RewardParams:
    """Eq. 9's constants: r = ±eta·tanh(1 / (lambda_r·θ + lambda_d·d))."""

    eta: float = dataclasses.field(metadata=_check(_positive))
    lambda_r: float = dataclasses.field(metadata=_check(_positive))
    lambda_d: float = dataclasses.field(metadata=_check(_positive))
    progress_scale: float = dataclasses.field(metadata=_check(_positive))
    """k of the progress form, reward per unit of E = λr·θ + λd·d."""
    improvement_tolerance: float = dataclasses.field(metadata=_check(_non_negative))
    """Eq. 9 counts θ (rad) or d (length unit) as shrunk only by more than this."""
    contact_penalty: float = dataclasses.field(metadata=_check(_non_negative))
    """The progress form's cost of a step in which the robot touches the table."""
    error_cost: float = dataclasses.field(metadata=_check(_non_negative))
    """Progress form: cost per step of the weighted error E left after the step (0: pure progress)."""


@dataclasses.dataclass(frozen=True)
class SacParams:
    learning_rate: float = dataclasses.field(metadata=_check(_positive))
    batch_size: int = dataclasses.field(metadata=_check(_positive))
    buffer_size: int = dataclasses.field(metadata=_check(_at_least_two))
    learning_starts: int = dataclasses.field(metadata=_check(_non_negative))
    train_freq: int = dataclasses.field(metadata=_check(_positive))
    gradient_steps: int = dataclasses.field(metadata=_check(_positive))
    gamma: float = dataclasses.field(metadata=_check(_fraction))
    """The discount: above 1 the critic's targets grow without bound."""
    tau: float = dataclasses.field(metadata=_check(_fraction))
    """The target critics' Polyak step (1: a copy; above 1 they would overshoot the critics)."""
    device: Literal["auto", "cpu", "cuda"]
    features_dim: int = dataclasses.field(metadata=_check(_positive))
    encoder_channels: int = dataclasses.field(metadata=_check(_positive))
    """Conv filters of the image encoder, all cameras together (with ``keypoints``: a multiple of the cameras)."""
    encoder_pool: Literal["flatten", "keypoints"]
    """How the encoder's conv maps become features (``dqpipe.learn.encoder``): ``flatten`` (every position into
    a linear layer) or ``keypoints`` (each camera's own convolutions, then each map's spatial-softmax mean
    position and covariance: where things are and which way they lie)."""
    augment: bool
    precision: Literal["auto", "bf16", "fp32"]
    asymmetric: bool
    torch_threads: int = dataclasses.field(metadata=_check(_positive))
    encoder: Literal["critic", "aux", "aux_only", "state"]
    """``critic``: the image encoder learns from the critic loss only; ``aux``: also from an auxiliary
    head regressing the true target pose from the image features (weight ``aux_weight``); ``aux_only``:
    from that head's loss alone (the critic reads the features, but its loss stops at them); ``state``:
    the actor reads the true target pose too (a state-based check, the image agent's upper bound)."""
    aux_weight: float = dataclasses.field(metadata=_check(_non_negative))
    aux_frame: Literal["base", "tcp"]
    """The frame the aux head estimates the target in: ``base`` (the robot base frame) or ``tcp`` (the TCP's
    frame, composed with the known TCP pose: the wrist camera sees the target relative to the gripper)."""
    warmup: Literal["random", "oracle"]
    """The behaviour policy of the first ``learning_starts`` steps: uniform random actions, or the
    scripted oracle with Gaussian noise of std ``warmup_noise`` (demonstrations in the replay buffer)."""
    warmup_noise: float = dataclasses.field(metadata=_check(_non_negative))
    warmup_yaw_offset_rad: float = dataclasses.field(metadata=_check(_non_negative))
    """With the oracle warm-up, each demonstration aims at its target turned about the vertical by its own
    offset, uniform in ±this (rad; 0: the true target): the gripper's yaw then gives the target's away no more."""
    aux_snapshots: int = dataclasses.field(metadata=_check(_non_negative))
    """With an aux head: 0, it learns from the replay batch's frames; else from this many posed scenes per
    training stage (``dqpipe.learn.snapshots``: an object placement, TCP poses set by IK, no physics),
    collected before the stage's first step, a batch of them every update."""
    aux_snapshot_frames: int = dataclasses.field(metadata=_check(_positive))
    """TCP poses per posed scene."""
    aux_snapshot_yaw_offset_rad: float = dataclasses.field(metadata=_check(_non_negative))
    """A posed TCP's yaw is the target's turned by a uniform ±this (rad) about the vertical."""
    aux_snapshot_position_noise_m: float = dataclasses.field(metadata=_check(_non_negative))
    aux_snapshot_tilt_rad: float = dataclasses.field(metadata=_check(_non_negative))
    """Std of the posed TCP's position noise (m, per axis) and of its random tilt (rotation vector, rad)."""
    initial_ent_coef: float = dataclasses.field(metadata=_check(_positive))
    """SAC's entropy coefficient α at the start (then tuned to the target entropy); SB3's default is 1."""
    overlap: bool
    """Run a rollout's updates in a background thread while the next rollout is collected (with the
    policy from before those updates: one rollout of lag). Deterministic, but another run than without."""


@dataclasses.dataclass(frozen=True)
class PretrainParams:
    steps: int = dataclasses.field(metadata=_check(_positive))
    eval_every: int = dataclasses.field(metadata=_check(_positive))
    eval_episodes: int = dataclasses.field(metadata=_check(_positive))


@dataclasses.dataclass(frozen=True)
class FinetuneParams:
    steps: int = dataclasses.field(metadata=_check(_positive))
    keep_replay_buffer: bool
    eval_every: int = dataclasses.field(metadata=_check(_positive))
    eval_episodes: int = dataclasses.field(metadata=_check(_positive))
    warmup: Literal["policy", "oracle"]
    """The behaviour of the first ``warmup_steps`` steps, before fine-tuning's first update: the
    pre-trained policy (sampled), or the noisy oracle (``sac.warmup_noise``): demonstrations of the new
    objects. Never uniform random actions: fine-tuning continues a trained agent."""
    warmup_steps: int = dataclasses.field(metadata=_check(_positive))


def _finger_count(value: int) -> str | None:
    return None if 1 <= value <= 3 else "must be 1, 2 or 3 (the hand has three fingers)"


@dataclasses.dataclass(frozen=True)
class GraspParams:
    """The manipulation task after each evaluation episode and its success test (:mod:`dqpipe.manipulation`).

    Lengths in metres, speeds in m/s, times in seconds of simulated time."""

    close_seconds: float = dataclasses.field(metadata=_check(_positive))
    """Close until each finger touches something or reaches its limit, for at most this long."""
    lift_m: float = dataclasses.field(metadata=_check(_positive))
    """Lift the TCP straight up this far, then carry it home along a straight line."""
    carry_speed_m_s: float = dataclasses.field(metadata=_check(_positive))
    waypoint_m: float = dataclasses.field(metadata=_check(_positive))
    """IK waypoints along the lift and the carry at most this far apart (and at most 0.05 rad)."""
    hold_seconds: float = dataclasses.field(metadata=_check(_non_negative))
    """Hold still at home before judging."""
    min_fingers: int = dataclasses.field(metadata=_check(_finger_count))
    """Success: at least this many fingers touch the object, which touches nothing else ..."""
    min_lift_m: float = dataclasses.field(metadata=_check(_positive))
    """... and is at least this much higher than where it started."""


GRASP_BEFORE_PARAMS = GraspParams(close_seconds=2.5, lift_m=0.10, carry_speed_m_s=0.2, waypoint_m=0.01, hold_seconds=1.0,
                                  min_fingers=2, min_lift_m=0.05)
"""The grasp every run made before ``evaluate.grasp`` was a param: what a params file without it means."""


@dataclasses.dataclass(frozen=True)
class EvaluateParams:
    episodes: int = dataclasses.field(metadata=_check(_episodes_for_the_camera_check))
    episode_seed: int = dataclasses.field(metadata=_check(_non_negative))
    success_thresholds_m: tuple[float, ...] = dataclasses.field(metadata=_check(_positive))
    success_threshold_rad: float = dataclasses.field(metadata=_check(_positive))
    blind_episodes: int = dataclasses.field(metadata=_check(_positive))
    """Training-distribution episodes (not the evaluation list) the blind baseline's fixed pose is fitted to."""
    grasp: GraspParams = GRASP_BEFORE_PARAMS


@dataclasses.dataclass(frozen=True)
class Params:
    """All of ``params.yaml``."""

    seed: int = dataclasses.field(metadata=_check(_non_negative))
    reward: Literal["dq", "euler", "euler_wrapped"]
    reward_form: Literal["eq9", "progress"]
    assets: AssetsParams
    objects: ObjectsParams
    convert: ConvertParams
    scene: SceneParams
    env: EnvParams
    reward_params: RewardParams
    sac: SacParams
    pretrain: PretrainParams
    finetune: FinetuneParams
    evaluate: EvaluateParams
    workers: int = dataclasses.field(default=0, metadata=_check(_non_negative))
    """Processes at once (0: one per CPU) for the work whose results do not depend on how it is split: the
    evaluation's episodes and a training stage's validation rounds (each episode in an env of its own) and posed
    scenes (in chunks, each in a fresh env). Neither a DVC dependency nor part of a run's fingerprint; params files
    from before it mean 0."""


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    return getattr(tp, "__name__", str(tp))


EXPONENT_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")
"""A number in exponent form that YAML 1.2 reads as a float but PyYAML (YAML 1.1, what the stages load with) reads
as text: ``3e-4``, ``1e5``, ``1.0e5``. DVC writes such floats itself (``dvc exp run -S sac.learning_rate=1e-5``
leaves ``learning_rate: 1e-05``, which DVC tracks as the float), so a float param takes them as that float."""


def exponent_float(value: Any) -> float | None:
    """``value`` as a float if it is text in :data:`EXPONENT_FLOAT`'s form, else None."""
    return float(value) if isinstance(value, str) and EXPONENT_FLOAT.fullmatch(value) else None


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it in the annotated form."""
    origin = get_origin(tp)
    if origin is Literal:
        valid = get_args(tp)
        if value not in valid:
            raise ConfigError(f"{where}={value!r} is not valid: use one of {', '.join(map(str, valid))}")
        return value
    if origin in (typing.Union, types.UnionType):
        raise TypeError(f"unions are not supported in params ({where})")
    if origin is tuple:
        args = get_args(tp)
        variable = len(args) == 2 and args[1] is Ellipsis
        if value is None and variable:  # `key:` with nothing after it is null in YAML, not an empty list
            raise ConfigError(f"{where} is empty (null): write [] for none, or list the values")
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        if variable:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where} must be a list of {len(args)} values, got {value!r}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if tp is float:
        if (number := exponent_float(value)) is None:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where} must be a number, got {value!r}")
            # (else an exponent float: unambiguous, the float YAML 1.2 and DVC read there, not text; PyYAML's
            # YAML 1.1 wants 3.0e-4)
            number = float(value)
        if not math.isfinite(number):
            # .inf passed every "> 0" check, and a reward weight of inf pays NaN.
            raise ConfigError(f"{where} must be a finite number, got {value!r}")
        return number
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported annotation {tp!r} at {where}")


def _build(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'params'} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields), key=str)  # key=str: YAML keys may be numbers too (`1: a`)
    if unknown:
        raise ConfigError(
            f"unknown parameter {where + '.' if where else ''}{unknown[0]}: "
            f"valid keys are {', '.join(fields)}"
        )
    kwargs = {}
    for name, field in fields.items():
        key = f"{where}.{name}" if where else name
        if name not in data:
            has_default = field.default is not dataclasses.MISSING
            if not has_default:
                raise ConfigError(f"missing parameter {key} ({_type_name(hints[name])}): add it to params.yaml")
            continue
        raw = data[name]
        if field.metadata.get("one_or_list") and not isinstance(raw, (list, tuple)):
            raw = [raw]  # a single value stands for a list of one
        value = _coerce(raw, hints[name], key)
        check = field.metadata.get("check")
        if check is not None:
            problems = [check(v) for v in (value if isinstance(value, tuple) else (value,))]
            problem = next((p for p in problems if p), None)
            if problem:
                raise ConfigError(f"{key}={data[name]!r} {problem}")
        kwargs[name] = value
    return cls(**kwargs)


def params_section(cls: type, data: dict, where: str):
    """Validate one section (e.g. EnvParams from a dict) as ``params.yaml`` would be."""
    return _build(cls, data, where)


def params_from_dict(data: dict) -> Params:
    """Validate a parsed ``params.yaml`` mapping. Raises ConfigError on the first problem."""
    if isinstance(data, dict) and isinstance(data.get("evaluate"), dict) and "workers" in data["evaluate"]:
        raise ConfigError("evaluate.workers is now the top-level workers (it counts the training's posed-scene "
                          "processes too): move it out of the evaluate section")
    params = _build(Params, data, "")
    _check_objects(params.objects, params.assets)
    _check_evaluate(params.evaluate)
    _check_ranges(params)
    if params.finetune.warmup_steps < params.sac.batch_size:
        raise ConfigError(
            f"finetune.warmup_steps={params.finetune.warmup_steps} is below sac.batch_size={params.sac.batch_size} "
            "(the first update needs a full batch): raise it"
        )
    if params.sac.aux_snapshots and params.sac.encoder not in ("aux", "aux_only"):
        raise ConfigError(
            f"sac.aux_snapshots={params.sac.aux_snapshots} trains the aux head, which sac.encoder={params.sac.encoder} "
            "does not have: set sac.encoder to aux or aux_only, or sac.aux_snapshots to 0"
        )
    return params


def _check_ranges(params: Params) -> None:
    """Params that bound one another: each range's low end below its high end, each stage with an update."""
    env, scene, sac = params.env, params.scene, params.sac
    if not env.min_tcp_height_m < env.max_tcp_height_m:  # the goal box's floor and ceiling (dqpipe.sim.robot)
        raise ConfigError(f"env.min_tcp_height_m={env.min_tcp_height_m} must be below env.max_tcp_height_m="
                          f"{env.max_tcp_height_m} (the TCP's floor and ceiling): lower the one or raise the other")
    for axis, low, high in zip("xy", env.workspace_low_xy_m, env.workspace_high_xy_m):
        if not low < high:
            raise ConfigError(f"env.workspace_low_xy_m={list(env.workspace_low_xy_m)} must be below "
                              f"env.workspace_high_xy_m={list(env.workspace_high_xy_m)} in {axis}: swap or widen them")
    if not scene.ground_z_m <= scene.table_top_z_m - scene.table_size_m[2]:  # the table stands on the ground
        raise ConfigError(f"scene.ground_z_m={scene.ground_z_m} is above the table's underside (scene.table_top_z_m - "
                          f"scene.table_size_m[2] = {scene.table_top_z_m - scene.table_size_m[2]:g}): lower it")
    if not scene.depth_near_m < scene.depth_far_m:  # the cameras' clipping planes (dqpipe.sim.cameras)
        raise ConfigError(f"scene.depth_near_m={scene.depth_near_m} must be below scene.depth_far_m={scene.depth_far_m} "
                          "(the cameras' depth range): swap them")
    # A stage's fresh agent updates only after its warm-up: at or past the stage's steps it would train nothing.
    if sac.learning_starts >= params.pretrain.steps:
        raise ConfigError(f"sac.learning_starts={sac.learning_starts} leaves pre-training (pretrain.steps="
                          f"{params.pretrain.steps}) no update: lower it below pretrain.steps")
    if params.finetune.warmup_steps >= params.finetune.steps:
        raise ConfigError(f"finetune.warmup_steps={params.finetune.warmup_steps} leaves fine-tuning (finetune.steps="
                          f"{params.finetune.steps}) no update: lower it below finetune.steps")
    if sac.buffer_size < sac.batch_size:
        raise ConfigError(f"sac.buffer_size={sac.buffer_size} is below sac.batch_size={sac.batch_size} (every batch "
                          "would repeat the same transitions): raise sac.buffer_size or lower sac.batch_size")


SUCCESS_RADIUS_M = 0.02
"""The paper's success radius: ``success_pose`` and the reports' headline rate use it."""


def _check_evaluate(evaluate: EvaluateParams) -> None:
    if not any(abs(t - SUCCESS_RADIUS_M) < 1e-12 for t in evaluate.success_thresholds_m):
        raise ConfigError(
            f"evaluate.success_thresholds_m={list(evaluate.success_thresholds_m)} must include {SUCCESS_RADIUS_M} "
            "(the success radius of success_pose and of the reports): add it to the list"
        )


def _check_objects(objects: ObjectsParams, assets: AssetsParams) -> None:
    # Imported here: the catalogue is data of the assets layer, config only reads it.
    from dqpipe.assets.catalogue import validate_object_ids

    if assets.objects != ("all",):
        validate_object_ids(assets.objects, where="assets.objects")
    validate_object_ids(objects.all_ids(), where="objects")
    prepared = assets.object_ids()
    unprepared = [object_id for object_id in objects.all_ids() if object_id not in prepared]
    if unprepared:
        raise ConfigError(f"objects names {', '.join(unprepared)}, which assets.objects={list(assets.objects)!r} leaves out "
                          "(no stage fetches or converts it): add it to assets.objects, or set assets.objects: all")
    outside = [object_id for object_id in objects.pretrain if object_id not in objects.train]
    if not objects.pretrain or outside:
        raise ConfigError(
            f"objects.pretrain={list(objects.pretrain)!r} must name objects that are also in objects.train "
            "(the curriculum fine-tunes on a superset)"
        )
    overlap = sorted(set(objects.train) & set(objects.held_out))
    if overlap:
        raise ConfigError(f"objects.held_out must not contain trained objects: remove {', '.join(overlap)}")


class _DuplicateKey(yaml.YAMLError):
    def __init__(self, key: Any, mark: Any):
        super().__init__(f"duplicate key {key!r}")
        self.key, self.mark = key, mark


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (``safe_load`` keeps the last silently,
    so the first of two ``seed:`` lines would look set and do nothing)."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue  # `<<:` merges are meant to be overridden
            key = self.construct_object(key_node, deep=deep)
            try:
                if key in seen:
                    raise _DuplicateKey(key, key_node.start_mark)
                seen.add(key)
            except TypeError:
                pass  # an unhashable key: the base loader refuses it with its own error
        return super().construct_mapping(node, deep=deep)


def load_yaml(path: str | Path) -> Any:
    """Parse a YAML file as the stages read ``params.yaml`` (PyYAML, duplicate keys refused); any problem is a
    ConfigError naming the file and the fix."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path} not found: run from the repository root or pass --params") from None
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise ConfigError(f"{path} cannot be read ({reason}): pass a readable YAML file") from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)
    except _DuplicateKey as exc:
        raise ConfigError(f"{path} line {exc.mark.line + 1} repeats the key {exc.key} (YAML keeps only the last): "
                          "delete one of them") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}{yaml_line(exc)} is not valid YAML: fix the syntax") from None


def yaml_line(exc: Exception) -> str:
    """`` line N`` where a YAML parser's error (PyYAML's or ruamel's) says where the problem is, else ``""``."""
    mark = getattr(exc, "problem_mark", None)
    return f" line {mark.line + 1}" if mark is not None else ""


def load_params(path: str | Path = "params.yaml") -> Params:
    """Read and validate ``params.yaml``; raise ConfigError with a one-line fix on any problem."""
    return params_from_dict(load_yaml(path) or {})
