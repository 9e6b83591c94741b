"""The reach task: which object, where, the grasp target on it, and the stateful episode (:class:`ReachTask`:
target, reward, step count, counted events).

Frames: positions in metres and quaternions in PyBullet's (x, y, z, w) order. The spawn
region and episode specs are in the robot base frame (z up, same orientation as the world);
``grasp_target`` works in whatever frame the object pose is given in (the env uses the base
frame) as long as its z axis is the table normal.

The grasp target of an object (documented per object in ``data/ycb/objects.json``):
  - position: above the object's centre of mass on the table normal, at the height of the
    object's top minus ``grasp_depth_m`` (capped at half the object's height, and never below
    the lowest TCP height at which the open fingertips clear the table), so the fingertips
    close around the upper part of the object;
  - orientation: the TCP's approach axis (+z of the TCP frame) points straight down into the
    object, and the gripper's yaw puts its closing direction across the object's principal
    horizontal axis (the long side of a box, the handle side of a mug...);
  - symmetric objects: a footprint with n-fold symmetry (n = 1, 2 or 4) has n equivalent yaws (2π/n apart; any
    yaw for a round footprint). With ``env.symmetric_target: home`` (the default) the target takes the one
    nearest the TCP's home yaw, fixed for the episode, so the agent is never asked to turn further than the
    object requires; it therefore jumps by 2π/n where two are equally near (``target_switch_margin``), and
    ``equivalent_angle_error`` measures to the nearest of them, which the evaluation reports beside the angle
    to the target. With ``nearest`` the target is that nearest equivalent grasp, chosen again from the TCP's
    orientation after every step (``nearest_equivalent_target``): the reward measures to it, and no object
    yaw makes the target jump.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from dqpipe.errors import AssetError

CONTINUOUS = 0
"""Symmetry order meaning 'any yaw is equivalent' (a round footprint)."""


@dataclasses.dataclass(frozen=True)
class ObjectInfo:
    """What the task needs to know about one converted YCB object (from the convert manifest)."""

    id: str
    urdf: Path
    rest_quat_xyzw: tuple[float, float, float, float]
    """Orientation of the object on the table at rest (before the episode's random yaw)."""
    com_height_m: float
    """Height of the centre of mass above the table top at rest."""
    top_height_m: float
    """Height of the object's highest point above the table top at rest."""
    principal_yaw_rad: float
    """Yaw of the footprint's principal (longest) horizontal axis at rest, about the table normal."""
    symmetry: int
    """Rotational symmetry order of the footprint about the table normal; 0 = continuous."""


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """One episode's draw: the object, its position on the table and its yaw (robot base frame)."""

    object_id: str
    position_xy_m: tuple[float, float]
    yaw_rad: float
    reset_seed: int = 0
    """Seeds the episode's other random draws (the home-joint noise) when it is replayed."""


def load_catalogue(manifest_path: Path, object_ids) -> dict[str, ObjectInfo]:
    """Read the convert stage's ``objects.json`` for ``object_ids``; AssetError names the fix."""
    try:
        manifest = json.loads(Path(manifest_path).read_text())
    except FileNotFoundError:
        raise AssetError(f"{manifest_path} not found: run `dvc repro convert` first") from None
    except json.JSONDecodeError:
        raise AssetError(f"{manifest_path} is corrupt: re-run `dvc repro convert --force`") from None
    objects = manifest.get("objects", manifest)
    catalogue = {}
    for object_id in object_ids:
        if object_id not in objects:
            raise AssetError(f"object {object_id} is not in {manifest_path}: add it to assets.objects in params.yaml (or set it to all) and run `dvc repro convert`")
        entry = objects[object_id]
        symmetry = entry["symmetry"]
        catalogue[object_id] = ObjectInfo(
            id=object_id,
            urdf=Path(manifest_path).parent / entry["paths"]["urdf"],
            rest_quat_xyzw=tuple(entry["resting_pose"]["quat_xyzw"]),
            com_height_m=float(entry["resting_pose"]["com_height_m"]),
            top_height_m=float(entry["top_height_m"]),
            principal_yaw_rad=float(entry["principal_yaw_rad"]),
            symmetry=CONTINUOUS if symmetry == "continuous" else int(symmetry),
        )
    return catalogue


def sample_episode(rng: np.random.Generator, object_ids, spawn_center_xy_m, spawn_half_extent_m) -> EpisodeSpec:
    """Draw an object uniformly, a position uniformly in the spawn rectangle and a yaw in [−π, π)."""
    object_id = object_ids[int(rng.integers(len(object_ids)))]
    offset = rng.uniform(-1.0, 1.0, size=2) * np.asarray(spawn_half_extent_m)
    xy = np.asarray(spawn_center_xy_m) + offset
    yaw = float(rng.uniform(-np.pi, np.pi))
    return EpisodeSpec(object_id, (float(xy[0]), float(xy[1])), yaw)


def episode_list(seed: int, count: int, object_ids, spawn_center_xy_m, spawn_half_extent_m) -> list[EpisodeSpec]:
    """A fixed list of ``count`` draws from ``seed``: the same for every agent, reward and training seed.

    Objects are taken in turn (episode i uses ``object_ids[i % len]``) so every object is
    evaluated equally often; positions and yaws come from the seed.
    Each episode's ``reset_seed`` (its home-joint noise) derives from the list's seed and its index.
    """
    rng = np.random.default_rng(seed)
    specs = []
    for index in range(count):
        spec = sample_episode(rng, object_ids, spawn_center_xy_m, spawn_half_extent_m)
        reset_seed = int(np.random.SeedSequence([seed, index]).generate_state(1)[0])
        specs.append(dataclasses.replace(spec, object_id=object_ids[index % len(object_ids)], reset_seed=reset_seed))
    return specs


def spawn_quat_xyzw(info: ObjectInfo, yaw_rad: float) -> np.ndarray:
    """The object's orientation for an episode: its resting orientation turned by ``yaw_rad`` about z."""
    return (Rotation.from_euler("z", yaw_rad) * Rotation.from_quat(info.rest_quat_xyzw)).as_quat()


def _from_rest(info: ObjectInfo, quat_xyzw) -> Rotation:
    """The rotation that took the object from its resting orientation to ``quat_xyzw``."""
    return Rotation.from_quat(quat_xyzw) * Rotation.from_quat(info.rest_quat_xyzw).inv()


def object_yaw_change(info: ObjectInfo, quat_xyzw) -> float:
    """How far the object's principal axis has turned about the table normal since rest, radians."""
    axis_now = _from_rest(info, quat_xyzw).apply([np.cos(info.principal_yaw_rad), np.sin(info.principal_yaw_rad), 0.0])
    return float(np.arctan2(axis_now[1], axis_now[0]) - info.principal_yaw_rad)


def tilt_rad(info: ObjectInfo, quat_xyzw) -> float:
    """Angle between the object's 'up' at rest and now, radians: 0 upright, π/2 on its side."""
    up_now = _from_rest(info, quat_xyzw).apply([0.0, 0.0, 1.0])
    return float(np.arccos(np.clip(up_now[2], -1.0, 1.0)))


def wrap_angle(angle: float) -> float:
    """Angle in [−π, π)."""
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def nearest_equivalent_yaw(yaw_rad: float, symmetry: int, reference_yaw_rad: float) -> float:
    """Of the yaws equivalent to ``yaw_rad`` under the symmetry, the one nearest ``reference_yaw_rad``."""
    if symmetry == CONTINUOUS:
        return reference_yaw_rad
    step = 2 * np.pi / symmetry
    k = np.round((reference_yaw_rad - yaw_rad) / step)
    return float(yaw_rad + k * step)


def grasp_target(
    info: ObjectInfo,
    object_position_m,
    object_quat_xyzw,
    table_top_z_m: float,
    *,
    reference_yaw_rad: float,
    grasp_depth_m: float,
    closing_yaw_offset_rad: float,
    min_height_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The TCP pose that grasps the object: (position (3,), quat_xyzw (4,)) in the object pose's frame.

    ``reference_yaw_rad`` is the TCP's yaw at reset (for symmetric objects); ``closing_yaw_offset_rad``
    is the yaw, in the TCP frame, of the direction the gripper closes along relative to its +x axis,
    so that closing happens across the principal axis. The target is never lower than
    ``min_height_m`` above the table, where the open fingertips would hit it.
    """
    principal_yaw_world = info.principal_yaw_rad + object_yaw_change(info, object_quat_xyzw)
    # The closing direction must be perpendicular to the principal axis. The target's z points down (the half-turn
    # about x below), so the offset c about the TCP's z is a turn of -c about the table normal: the closing direction's
    # yaw is yaw - c.
    yaw = principal_yaw_world + np.pi / 2 + closing_yaw_offset_rad
    yaw = wrap_angle(nearest_equivalent_yaw(yaw, info.symmetry, reference_yaw_rad))
    depth = min(grasp_depth_m, 0.5 * info.top_height_m)
    position = np.array(object_position_m, dtype=np.float64)
    position[2] = table_top_z_m + max(info.top_height_m - depth, min_height_m)
    # Approach axis (+z) down: a half-turn about x, then the yaw about the table normal.
    return position, (Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi)).as_quat()


def tcp_yaw(tcp_quat_xyzw) -> float:
    """Yaw about the table normal of the TCP's +x axis, radians."""
    x_axis = Rotation.from_quat(tcp_quat_xyzw).apply([1.0, 0.0, 0.0])
    return float(np.arctan2(x_axis[1], x_axis[0]))


def _nearest_equivalent_turn(tcp_quat_xyzw, target_quat_xyzw, symmetry: int) -> tuple[float, float]:
    """(φ, c): the turn φ (radians) about the table normal that takes the target to the equivalent grasp nearest
    the TCP's orientation, and c = cos(angle left / 2), in [0, 1]."""
    # The angle from TCP to Rz(φ)·target is the rotation angle of Rz(φ)·P, P = target·tcp⁻¹ (a conjugate of
    # tcp⁻¹·Rz(φ)·target); its quaternion's scalar part is cos(φ/2)·w − sin(φ/2)·z.
    x, y, z, w = (Rotation.from_quat(target_quat_xyzw) * Rotation.from_quat(tcp_quat_xyzw).inv()).as_quat()
    if symmetry == CONTINUOUS:
        return 2.0 * float(np.arctan2(-z, w)), float(np.hypot(w, z))
    half_turns = np.pi * np.arange(symmetry) / symmetry
    scalars = np.abs(np.cos(half_turns) * w - np.sin(half_turns) * z)
    nearest = int(np.argmax(scalars))
    return 2.0 * float(half_turns[nearest]), float(scalars[nearest])


def equivalent_angle_error(tcp_quat_xyzw, target_quat_xyzw, symmetry: int) -> float:
    """Rotation angle (radians, [0, π]) from the TCP's orientation to the nearest grasp orientation that the
    object's footprint symmetry makes equivalent to the target's: the target turned about the table normal (z of
    the quaternions' frame) by a multiple of 2π/``symmetry``, or by any angle for a round footprint
    (:data:`CONTINUOUS`: the tilt alone counts). For ``symmetry`` 1 it is the plain angle to the target.

    With ``env.symmetric_target: home`` the task's target is the one of these nearest the TCP's home yaw, so it
    jumps by 2π/n where two are equally near; a grasp of the other one is as good, and this angle does not
    count it as an error.
    """
    _, scalar = _nearest_equivalent_turn(tcp_quat_xyzw, target_quat_xyzw, symmetry)
    return float(2.0 * np.arccos(np.clip(scalar, 0.0, 1.0)))


def nearest_equivalent_target(tcp_quat_xyzw, target_quat_xyzw, symmetry: int) -> np.ndarray:
    """The grasp orientation (quat_xyzw, the quaternions' frame) equivalent to the target's that is nearest the
    TCP's: the one :func:`equivalent_angle_error` measures to, so the rotation angle from the TCP to it is that
    error. The target itself where it is the nearest (returned unchanged, bit for bit)."""
    turn, _ = _nearest_equivalent_turn(tcp_quat_xyzw, target_quat_xyzw, symmetry)
    if turn == 0.0:
        return np.array(target_quat_xyzw, dtype=np.float64)
    return (Rotation.from_euler("z", turn) * Rotation.from_quat(target_quat_xyzw)).as_quat()


NEAR_TARGET_JUMP_RAD = 0.1
"""Switch margin (radians) under which the benchmarks count an episode as near a jump of the target."""


def target_switch_margin(target_quat_xyzw, symmetry: int, reference_yaw_rad: float) -> float:
    """How far (radians about the table normal) the object would have to turn for the task's target to jump to
    another equivalent yaw: 0 where two equivalent yaws are equally near ``reference_yaw_rad`` (the TCP's home
    yaw), π/n at most. NaN where the target never jumps (symmetry 1, or a round footprint; and every object
    under ``env.symmetric_target: nearest``, see :meth:`ReachTask.target_switch_margin`)."""
    if symmetry in (CONTINUOUS, 1):
        return float("nan")
    return float(np.pi / symmetry - abs(wrap_angle(tcp_yaw(target_quat_xyzw) - reference_yaw_rad)))


def turned_to_switch_margin(spec: EpisodeSpec, target_quat_xyzw, symmetry: int, reference_yaw_rad: float,
                            margin_rad: float) -> EpisodeSpec:
    """``spec`` with its object turned about the table normal until the home target's :func:`target_switch_margin`
    is ``margin_rad`` (in [0, π/n]; ``target_quat_xyzw`` is ``spec``'s home target, for ``symmetry`` n = 2 or 4):
    the same object and place, its target on the same side of the jump (benchmarks probe policies there)."""
    if symmetry not in (2, 4):
        raise ValueError(f"symmetry {symmetry}: only an n-fold footprint's target jumps")
    margin = target_switch_margin(target_quat_xyzw, symmetry, reference_yaw_rad)
    # Turning the object turns its target with it until the jump: the margin shrinks by a turn away from the
    # home yaw, on the side the target already lies.
    side = 1.0 if wrap_angle(tcp_yaw(target_quat_xyzw) - reference_yaw_rad) >= 0 else -1.0
    return dataclasses.replace(spec, yaw_rad=wrap_angle(spec.yaw_rad + side * (margin - margin_rad)))


EPISODE_EVENTS = ("table_contacts", "object_contacts", "knock_overs", "ik_failures")
"""What :class:`ReachTask` counts per episode instead of ending it (``events``), in the episode tables' order."""


class ReachTask:
    """One reach episode at a time: the object, its grasp target, the reward, the step count and the events.

    It places the episode's object in the :class:`~dqpipe.sim.world.World` (held static while reaching
    with ``reach_object: static``), computes the grasp target, and from the TCP pose after each step the
    error, the reward (``measure`` × ``reward_fn``, see :mod:`dqpipe.rewards`) and the events counted
    instead of ending the episode (table and object contacts, knock-overs, IK refusals). Poses in the robot base
    frame: positions in metres, quaternions (x, y, z, w).
    """

    def __init__(self, world, catalogue: dict[str, ObjectInfo], cfg, reward_params, *, measure, reward_fn,
                 table_top_base_z_m: float, reference_yaw_rad: float, closing_yaw_offset_rad: float):
        self.world, self.catalogue, self.cfg, self.reward_params = world, catalogue, cfg, reward_params
        self.measure, self.reward_fn = measure, reward_fn
        self.table_top_base_z_m = table_top_base_z_m
        self.reference_yaw_rad, self.closing_yaw_offset_rad = reference_yaw_rad, closing_yaw_offset_rad
        self.object_body: int | None = None
        self.loaded_object_id: str | None = None
        self.episode: EpisodeSpec | None = None
        self.target_position = np.zeros(3)
        self.target_quat_xyzw = np.array([0.0, 0.0, 0.0, 1.0])
        self.home_target_quat_xyzw = self.target_quat_xyzw
        """The target's orientation under ``env.symmetric_target: home``: the equivalent grasp nearest the TCP's
        home yaw, fixed for the episode (``target_quat_xyzw`` itself in that mode)."""
        self.previous_error = None
        self.steps = 0
        self.events = dict.fromkeys(EPISODE_EVENTS, 0)

    def reset(self, spec: EpisodeSpec, tcp_position, tcp_quat_xyzw):
        """Place ``spec``'s object, compute its grasp target and the starting error; returns the error."""
        self.episode = spec
        self._place_object(spec)
        self._aim_at_the_object()
        self.target_quat_xyzw = self.target_quat_for(tcp_quat_xyzw)
        self.previous_error = self.measure(tcp_position, tcp_quat_xyzw, self.target_position, self.target_quat_xyzw)
        self.steps = 0
        self.events = dict.fromkeys(EPISODE_EVENTS, 0)
        return self.previous_error

    def step(self, tcp_position, tcp_quat_xyzw, *, table_contact: bool, ik_failed: bool, object_contact: bool = False):
        """Score a finished step from the TCP pose after it: (reward, error, knocked_over, truncated).

        ``object_contact``: the step ended with the arm or hand on the object (as ``table_contact``: the contacts after
        its last physics substep). Counted (``events["object_contacts"]``), never rewarded: under ``reach_object:
        static`` such a touch pushes against an object that cannot move, which a real one would have given way to, so
        the grasp that follows may start from a pose reality would not give.
        """
        self.steps += 1
        if self.cfg.reach_object == "dynamic":
            # The arm can push a free object: the target is the grasp of where it is now. Regression: it stayed
            # where the object was at reset, so the reward, the oracle and the errors aimed at an empty place.
            self._aim_at_the_object()
        self.target_quat_xyzw = self.target_quat_for(tcp_quat_xyzw)
        error = self.measure(tcp_position, tcp_quat_xyzw, self.target_position, self.target_quat_xyzw)
        reward = self.reward_fn(error, self.previous_error, self.reward_params,
                                rotation_controlled=self.cfg.action_space == "pose", table_contact=table_contact)
        self.previous_error = error
        knocked_over = self.knocked_over()
        self.events["table_contacts"] += table_contact
        self.events["object_contacts"] += object_contact
        self.events["knock_overs"] += knocked_over
        self.events["ik_failures"] += ik_failed
        return float(reward), error, knocked_over, self.steps >= self.cfg.max_steps

    def _aim_at_the_object(self) -> None:
        """The grasp target (position and the home orientation) of the object's pose now."""
        object_position, object_quat = self.object_pose()
        self.target_position, self.home_target_quat_xyzw = grasp_target(
            self.catalogue[self.episode.object_id], object_position, object_quat, self.table_top_base_z_m,
            reference_yaw_rad=self.reference_yaw_rad, grasp_depth_m=self.cfg.grasp_depth_m,
            closing_yaw_offset_rad=self.closing_yaw_offset_rad, min_height_m=self.cfg.min_tcp_height_m,
        )

    def target_quat_for(self, tcp_quat_xyzw) -> np.ndarray:
        """The target orientation (quat_xyzw, base frame) in force while the TCP has this orientation: the home
        target (``env.symmetric_target: home``), or its equivalent grasp nearest the TCP (``nearest``)."""
        if self.cfg.symmetric_target == "home":
            return self.home_target_quat_xyzw
        return nearest_equivalent_target(tcp_quat_xyzw, self.home_target_quat_xyzw,
                                         self.catalogue[self.episode.object_id].symmetry)

    def target_switch_margin(self) -> float:
        """How far (radians) the object would have to turn for the target to jump (:func:`target_switch_margin`);
        NaN under ``env.symmetric_target: nearest``, whose target follows the TCP and never jumps with the object."""
        if self.cfg.symmetric_target == "nearest":
            return float("nan")
        return target_switch_margin(self.home_target_quat_xyzw, self.catalogue[self.episode.object_id].symmetry,
                                    self.reference_yaw_rad)

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The object's pose in the robot base frame (position m, quat_xyzw)."""
        return self.world.pose_world_to_base(*self.world.body_pose(self.object_body))

    def knocked_over(self) -> bool:
        """The object is tilted past ``max_object_tilt_rad`` from rest, or fallen below the table top."""
        if self.world.is_static(self.object_body):
            return False  # a held object stays at its upright spawn pose: nothing can move it
        position, quat = self.object_pose()
        info = self.catalogue[self.episode.object_id]
        return bool(tilt_rad(info, quat) > self.cfg.max_object_tilt_rad or position[2] < self.table_top_base_z_m)

    def release_object(self) -> None:
        """Give a held (``reach_object: static``) object back its real mass, for the grasp."""
        self.world.set_static(self.object_body, False)

    def _place_object(self, spec: EpisodeSpec) -> None:
        info = self.catalogue[spec.object_id]
        position_base = np.array([*spec.position_xy_m, self.table_top_base_z_m + info.com_height_m])
        position_world, quat_world = self.world.pose_base_to_world(position_base, spawn_quat_xyzw(info, spec.yaw_rad))
        if self.object_body is not None and self.loaded_object_id == spec.object_id:
            # The same object again in a world that has not stepped (the posed scenes' renders): move it, not reload it.
            self.world.set_static(self.object_body, False)
            self.world.set_body_pose(self.object_body, position_world, quat_world)
        else:
            if self.object_body is not None:
                self.world.remove_body(self.object_body)
            self.object_body = self.world.load_object(info.urdf, position_world, quat_world)
            self.loaded_object_id = spec.object_id
            # Placed as a moved one is: loadURDF's pose differs from a teleport's in the last bits, and an
            # episode must not depend on whether its object was already there.
            self.world.set_body_pose(self.object_body, position_world, quat_world)
        if self.cfg.reach_object == "static":
            self.world.set_static(self.object_body, True)
