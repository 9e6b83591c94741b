"""The PyBullet world: one physics client, the table, the ground under it, robot and object bodies, stepping, contacts.

A :class:`World` owns exactly one PyBullet client (``p.connect(p.DIRECT)``, headless) and passes its
``physicsClientId`` on every call; nothing in dqpipe uses PyBullet's global default client.

Frames and units:

- **world**: PyBullet's inertial frame, z up, metres.
- **robot base**: the world frame translated to ``robot_base_xyz_m`` and turned by
  ``robot_base_yaw_rad`` about world z (0 by default, i.e. same orientation as the world).
- **body frame**: the frame of a body's URDF root link, the frame ``loadURDF`` places at
  ``basePosition``. PyBullet's own ``getBasePositionAndOrientation`` reports the root link's
  *inertial* (centre-of-mass) frame instead; :meth:`World.body_pose` and :meth:`World.set_body_pose`
  convert, so every pose here is the URDF frame.

Quaternions are PyBullet's (x, y, z, w) and are named ``*_xyzw``.
Same calls on two worlds give bit-identical states: PyBullet in DIRECT mode is deterministic.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from types import TracebackType
from typing import Sequence

import numpy as np
import pybullet as p

from dqpipe.physics import TIME_STEP_S
from dqpipe.errors import AssetError

Vec3 = tuple[float, float, float]
QuatXYZW = tuple[float, float, float, float]

IDENTITY_QUAT_XYZW: QuatXYZW = (0.0, 0.0, 0.0, 1.0)
DEFAULT_TIME_STEP_S = TIME_STEP_S
GRAVITY_M_S2 = 9.81
GROUND_HALF_WIDTH_M = 20.0  # metres about the robot base: far wider than the table, wherever an object leaves it
GROUND_HALF_THICKNESS_M = 0.5  # thick, so that a fast body cannot tunnel through it in one time step


@dataclasses.dataclass(frozen=True)
class Contact:
    """One contact point between two bodies (PyBullet's ``getContactPoints`` row, named).

    Positions are in the world frame (metres); ``normal_on_b`` points from B to A;
    ``distance_m`` is negative for penetration; ``normal_force_n`` in newtons.
    """

    body_a: int
    body_b: int
    link_a: int
    link_b: int
    position_on_a_world_m: Vec3
    position_on_b_world_m: Vec3
    normal_on_b: Vec3
    distance_m: float
    normal_force_n: float


class World:
    """One headless PyBullet client holding the table, the robot and the objects.

    Args:
        table_size_m: table box extents (x, y, z) in metres.
        table_top_z_m: world z of the table's top surface.
        robot_base_xyz_m: world position of the robot base frame's origin.
        spawn_center_xy_m: centre of the object spawn region, robot base frame (x, y).
        spawn_half_extent_m: half sizes (x, y) of the spawn region, robot base frame.
        table_friction: Coulomb friction coefficient of the table top (:meth:`add_table`).
        ground_z_m: world z of the ground under the table (:meth:`add_ground`).
        robot_base_yaw_rad: rotation of the robot base frame about world z.
        time_step_s: physics time step.
        gravity_m_s2: magnitude of gravity along world -z.

    Use :meth:`from_scene` to build one from :class:`dqpipe.config.SceneParams`.
    """

    def __init__(
        self,
        *,
        table_size_m: Sequence[float],
        table_top_z_m: float,
        robot_base_xyz_m: Sequence[float],
        spawn_center_xy_m: Sequence[float],
        spawn_half_extent_m: Sequence[float],
        table_friction: float,
        ground_z_m: float = 0.0,
        robot_base_yaw_rad: float = 0.0,
        time_step_s: float = DEFAULT_TIME_STEP_S,
        gravity_m_s2: float = GRAVITY_M_S2,
    ) -> None:
        self.table_size_m: Vec3 = tuple(float(v) for v in table_size_m)  # type: ignore[assignment]
        self.table_top_z_m = float(table_top_z_m)
        self.robot_base_xyz_m: Vec3 = tuple(float(v) for v in robot_base_xyz_m)  # type: ignore[assignment]
        self.spawn_center_xy_m = (float(spawn_center_xy_m[0]), float(spawn_center_xy_m[1]))
        self.spawn_half_extent_m = (float(spawn_half_extent_m[0]), float(spawn_half_extent_m[1]))
        self.robot_base_yaw_rad = float(robot_base_yaw_rad)
        self.table_friction = float(table_friction)
        self.ground_z_m = float(ground_z_m)
        self.time_step_s = float(time_step_s)
        self.table_id: int | None = None
        self.ground_id: int | None = None
        self.robot_id: int | None = None
        self._dynamics: dict[int, tuple[float, tuple[float, float, float]]] = {}  # of bodies held static
        self.steps_taken = 0
        """Physics steps taken so far (:meth:`step`): a world that has stepped carries solver state no reset removes."""

        self.client_id: int = p.connect(p.DIRECT)
        self._closed = False
        p.resetSimulation(physicsClientId=self.client_id)
        p.setTimeStep(self.time_step_s, physicsClientId=self.client_id)
        p.setGravity(0.0, 0.0, -float(gravity_m_s2), physicsClientId=self.client_id)

        cos_y, sin_y = math.cos(self.robot_base_yaw_rad), math.sin(self.robot_base_yaw_rad)
        # Rotation robot-base -> world (about z only).
        self._base_rot = np.array([[cos_y, -sin_y, 0.0], [sin_y, cos_y, 0.0], [0.0, 0.0, 1.0]])
        self._base_quat_xyzw: QuatXYZW = (0.0, 0.0, math.sin(self.robot_base_yaw_rad / 2), math.cos(self.robot_base_yaw_rad / 2))

    @staticmethod
    def kwargs_from_scene(scene) -> dict:
        """The constructor's scene arguments from a :class:`dqpipe.config.SceneParams`."""
        return dict(
            table_size_m=scene.table_size_m,
            table_top_z_m=scene.table_top_z_m,
            robot_base_xyz_m=scene.robot_base_xyz_m,
            spawn_center_xy_m=scene.spawn_center_xy_m,
            spawn_half_extent_m=scene.spawn_half_extent_m,
            table_friction=scene.table_friction,
            ground_z_m=scene.ground_z_m,
        )

    @classmethod
    def from_scene(cls, scene, **kwargs) -> "World":
        """Build from a :class:`dqpipe.config.SceneParams`; ``kwargs`` go to the constructor."""
        return cls(**cls.kwargs_from_scene(scene), **kwargs)

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Disconnect the client. Safe to call twice."""
        if not self._closed:
            p.disconnect(physicsClientId=self.client_id)
            self._closed = True

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "World":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def __del__(self) -> None:  # a forgotten world must not leak a client
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ frames
    @property
    def robot_base_quat_xyzw(self) -> QuatXYZW:
        """Orientation of the robot base frame in the world frame."""
        return self._base_quat_xyzw

    @property
    def spawn_center_world_m(self) -> np.ndarray:
        """Spawn region centre on the table top, world frame (x, y, z), metres."""
        x, y = self.spawn_center_xy_m
        xyz = self.base_to_world(np.array([x, y, 0.0]))
        xyz[2] = self.table_top_z_m
        return xyz

    def world_to_base(self, position_world_m: np.ndarray | Sequence[float]) -> np.ndarray:
        """World-frame position(s) (..., 3) -> robot-base-frame position(s), metres."""
        pos = np.asarray(position_world_m, dtype=float)
        return (pos - np.asarray(self.robot_base_xyz_m)) @ self._base_rot

    def base_to_world(self, position_base_m: np.ndarray | Sequence[float]) -> np.ndarray:
        """Robot-base-frame position(s) (..., 3) -> world-frame position(s), metres."""
        pos = np.asarray(position_base_m, dtype=float)
        return pos @ self._base_rot.T + np.asarray(self.robot_base_xyz_m)

    def pose_world_to_base(self, position_world_m, quat_world_xyzw) -> tuple[np.ndarray, np.ndarray]:
        """A world-frame pose -> the same pose in the robot base frame (position m, quat xyzw)."""
        inv_pos, inv_quat = p.invertTransform(self.robot_base_xyz_m, self._base_quat_xyzw)
        pos, quat = p.multiplyTransforms(inv_pos, inv_quat, list(position_world_m), list(quat_world_xyzw))
        return np.array(pos), np.array(quat)

    def pose_base_to_world(self, position_base_m, quat_base_xyzw) -> tuple[np.ndarray, np.ndarray]:
        """A robot-base-frame pose -> the same pose in the world frame (position m, quat xyzw)."""
        pos, quat = p.multiplyTransforms(
            self.robot_base_xyz_m, self._base_quat_xyzw, list(position_base_m), list(quat_base_xyzw)
        )
        return np.array(pos), np.array(quat)

    # ------------------------------------------------------------------ bodies
    def add_table(
        self,
        *,
        lateral_friction: float | None = None,
        center_xy_m: Sequence[float] | None = None,
        rgba: Sequence[float] = (0.55, 0.45, 0.35, 1.0),
    ) -> int:
        """Add the static table (a box) whose top lies at ``table_top_z_m``; return its body id.

        Args:
            lateral_friction: Coulomb friction coefficient of the table top (default: the world's ``table_friction``).
            center_xy_m: world (x, y) of the table centre. Default: midway between the robot
                base and the spawn centre, so both stand on the table.
            rgba: colour, 0-1.
        """
        if self.table_id is not None:
            raise RuntimeError("the table is already in this world")
        sx, sy, sz = self.table_size_m
        if center_xy_m is None:
            spawn = self.spawn_center_world_m
            center_xy_m = ((self.robot_base_xyz_m[0] + spawn[0]) / 2, (self.robot_base_xyz_m[1] + spawn[1]) / 2)
        half = [sx / 2, sy / 2, sz / 2]
        cid = self.client_id
        collision = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=list(rgba), physicsClientId=cid)
        center = [float(center_xy_m[0]), float(center_xy_m[1]), self.table_top_z_m - sz / 2]
        self.table_id = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=collision,
            baseVisualShapeIndex=visual,
            basePosition=center,
            physicsClientId=cid,
        )
        friction = self.table_friction if lateral_friction is None else lateral_friction
        p.changeDynamics(self.table_id, -1, lateralFriction=float(friction), physicsClientId=cid)
        if self.robot_id is not None:
            self._ignore_table_for_robot_base(self.robot_id)
        return self.table_id

    def add_ground(self) -> int:
        """Add the static ground whose top lies at ``ground_z_m``; return its body id.

        Why: without it an object thrown off the table fell until the episode ended (a grasp's lift of -40 m). It is
        a box, not an infinite plane, so that nothing far above it (the arm, the table's objects) pairs with it in
        the broad phase; and its visual is fully transparent, which PyBullet's renderer skips (a body with no visual
        is drawn from its collision shape), so the cameras' images are those of a world without it.
        """
        if self.ground_id is not None:
            raise RuntimeError("the ground is already in this world")
        cid = self.client_id
        half = [GROUND_HALF_WIDTH_M, GROUND_HALF_WIDTH_M, GROUND_HALF_THICKNESS_M]
        self.ground_id = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid),
            baseVisualShapeIndex=p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.0, 0.0, 0.0, 0.0],
                                                     physicsClientId=cid),
            basePosition=[self.robot_base_xyz_m[0], self.robot_base_xyz_m[1], self.ground_z_m - GROUND_HALF_THICKNESS_M],
            physicsClientId=cid,
        )
        return self.ground_id

    def load_robot(
        self,
        urdf_path: str | Path,
        base_xyz_m: Sequence[float] | None = None,
        *,
        self_collision: bool = True,
        extra_flags: int = 0,
    ) -> int:
        """Load a fixed-base robot URDF; return its body id.

        Args:
            urdf_path: the robot's URDF (mesh paths relative to it).
            base_xyz_m: world position of the URDF root link; default ``robot_base_xyz_m``.
                Orientation is the robot base frame's (yaw ``robot_base_yaw_rad``).
            self_collision: enable link-link collisions, except between a link and its parent
                (adjacent links of an arm always touch at their joints).
            extra_flags: more ``pybullet.URDF_*`` flags, OR-ed in.

        Collisions between the table and the robot links rigidly fixed to the base are disabled:
        the base stands on the table, and that contact is not a collision anyone wants to see.
        """
        path = _existing_file(urdf_path, "robot URDF")
        flags = p.URDF_USE_INERTIA_FROM_FILE | int(extra_flags)
        if self_collision:
            flags |= p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
        base = self.robot_base_xyz_m if base_xyz_m is None else tuple(float(v) for v in base_xyz_m)
        body = p.loadURDF(
            str(path),
            basePosition=list(base),
            baseOrientation=list(self._base_quat_xyzw),
            useFixedBase=True,
            flags=flags,
            physicsClientId=self.client_id,
        )
        self.robot_id = body
        if self.table_id is not None:
            self._ignore_table_for_robot_base(body)
        return body

    def load_object(
        self,
        urdf_path: str | Path,
        position_world_m: Sequence[float],
        quat_xyzw: Sequence[float] = IDENTITY_QUAT_XYZW,
        *,
        fixed: bool = False,
        global_scaling: float = 1.0,
    ) -> int:
        """Load an object URDF with its root link frame at the given world pose; return its body id."""
        path = _existing_file(urdf_path, "object URDF")
        return p.loadURDF(
            str(path),
            basePosition=[float(v) for v in position_world_m],
            baseOrientation=[float(v) for v in quat_xyzw],
            useFixedBase=bool(fixed),
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            globalScaling=float(global_scaling),
            physicsClientId=self.client_id,
        )

    def remove_body(self, body_id: int) -> None:
        """Remove a body from the world."""
        p.removeBody(body_id, physicsClientId=self.client_id)
        self._dynamics.pop(body_id, None)
        if body_id == self.robot_id:
            self.robot_id = None
        if body_id == self.table_id:
            self.table_id = None

    def body_ids(self) -> list[int]:
        """Ids of every body in the world, ascending."""
        cid = self.client_id
        return sorted(p.getBodyUniqueId(i, physicsClientId=cid) for i in range(p.getNumBodies(physicsClientId=cid)))

    def joint_indices(self, body_id: int) -> dict[str, int]:
        """Joint index of every joint of the body, by its URDF joint name."""
        cid = self.client_id
        return {
            p.getJointInfo(body_id, j, physicsClientId=cid)[1].decode(): j
            for j in range(p.getNumJoints(body_id, physicsClientId=cid))
        }

    def link_index(self, body_id: int, link_name: str) -> int:
        """Index of the link named ``link_name`` (its URDF name); -1 for the root link."""
        cid = self.client_id
        if p.getBodyInfo(body_id, physicsClientId=cid)[0].decode() == link_name:
            return -1
        names = []
        for j in range(p.getNumJoints(body_id, physicsClientId=cid)):
            name = p.getJointInfo(body_id, j, physicsClientId=cid)[12].decode()
            if name == link_name:
                return j
            names.append(name)
        raise KeyError(f"body {body_id} has no link {link_name!r}; links: {', '.join(names)}")

    # ------------------------------------------------------------------ poses
    def body_pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the body's URDF root-link frame: (position m (3,), quat xyzw (4,))."""
        cid = self.client_id
        com_pos, com_quat = p.getBasePositionAndOrientation(body_id, physicsClientId=cid)
        local_pos, local_quat = p.getDynamicsInfo(body_id, -1, physicsClientId=cid)[3:5]
        inv_pos, inv_quat = p.invertTransform(local_pos, local_quat)
        pos, quat = p.multiplyTransforms(com_pos, com_quat, inv_pos, inv_quat)
        return np.array(pos), np.array(quat)

    def set_body_pose(
        self,
        body_id: int,
        position_world_m: Sequence[float],
        quat_xyzw: Sequence[float] = IDENTITY_QUAT_XYZW,
        *,
        zero_velocity: bool = True,
    ) -> None:
        """Teleport the body's URDF root-link frame to a world pose (and stop it, by default)."""
        cid = self.client_id
        local_pos, local_quat = p.getDynamicsInfo(body_id, -1, physicsClientId=cid)[3:5]
        com_pos, com_quat = p.multiplyTransforms(list(position_world_m), list(quat_xyzw), local_pos, local_quat)
        p.resetBasePositionAndOrientation(body_id, com_pos, com_quat, physicsClientId=cid)
        if zero_velocity:
            p.resetBaseVelocity(body_id, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=cid)

    def link_pose(self, body_id: int, link_index: int) -> tuple[np.ndarray, np.ndarray]:
        """World pose of a link's URDF frame (not its centre of mass): (position m, quat xyzw)."""
        if link_index == -1:
            return self.body_pose(body_id)
        state = p.getLinkState(body_id, link_index, computeForwardKinematics=True, physicsClientId=self.client_id)
        return np.array(state[4]), np.array(state[5])

    # ------------------------------------------------------------------ physics
    def step(self, n: int = 1) -> None:
        """Advance the simulation by ``n`` time steps of ``time_step_s``."""
        for _ in range(int(n)):
            p.stepSimulation(physicsClientId=self.client_id)
        self.steps_taken += int(n)

    def contacts(self, body_a: int, body_b: int | None = None, link_a: int | None = None) -> list[Contact]:
        """Contact points of ``body_a`` (optionally only its link ``link_a``) with ``body_b`` or any body.

        Valid after :meth:`step` (PyBullet computes contacts during the step).
        """
        kwargs: dict = {"bodyA": body_a, "physicsClientId": self.client_id}
        if body_b is not None:
            kwargs["bodyB"] = body_b
        if link_a is not None:
            kwargs["linkIndexA"] = link_a
        rows = p.getContactPoints(**kwargs) or ()
        return [
            Contact(
                body_a=r[1], body_b=r[2], link_a=r[3], link_b=r[4],
                position_on_a_world_m=tuple(r[5]), position_on_b_world_m=tuple(r[6]),
                normal_on_b=tuple(r[7]), distance_m=float(r[8]), normal_force_n=float(r[9]),
            )
            for r in rows
        ]

    def set_static(self, body_id: int, static: bool) -> None:
        """Hold a body's root link in place (mass 0: PyBullet's static body; contacts cannot move it),
        or give it back the mass and inertia it was loaded with."""
        cid = self.client_id
        if static:
            if body_id not in self._dynamics:
                mass, _, inertia, *_ = p.getDynamicsInfo(body_id, -1, physicsClientId=cid)
                self._dynamics[body_id] = (mass, inertia)
            p.changeDynamics(body_id, -1, mass=0.0, physicsClientId=cid)
        elif body_id in self._dynamics:
            mass, inertia = self._dynamics.pop(body_id)
            p.changeDynamics(body_id, -1, mass=mass, localInertiaDiagonal=inertia, physicsClientId=cid)
            p.resetBaseVelocity(body_id, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=cid)

    def is_static(self, body_id: int) -> bool:
        """Whether :meth:`set_static` holds the body in place now."""
        return body_id in self._dynamics

    def disable_collision(self, body_a: int, body_b: int, link_a: int = -1, link_b: int = -1) -> None:
        """Never collide this pair of links (-1: the root link)."""
        p.setCollisionFilterPair(body_a, body_b, link_a, link_b, enableCollision=0, physicsClientId=self.client_id)

    # ------------------------------------------------------------------ state
    def save_state(self) -> int:
        """Snapshot the whole simulation in memory (for fast resets); return its id.

        A snapshot holds body states, not the set of bodies: restore only into the same bodies.
        """
        return p.saveState(physicsClientId=self.client_id)

    def restore_state(self, state_id: int) -> None:
        """Return the simulation to a snapshot made by :meth:`save_state`."""
        p.restoreState(stateId=state_id, physicsClientId=self.client_id)

    def remove_state(self, state_id: int) -> None:
        """Free a snapshot."""
        p.removeState(state_id, physicsClientId=self.client_id)

    # ------------------------------------------------------------------ private
    def _ignore_table_for_robot_base(self, robot_id: int) -> None:
        """Disable table collisions for the root link and links welded to it by fixed joints."""
        cid = self.client_id
        welded = {-1}
        for j in range(p.getNumJoints(robot_id, physicsClientId=cid)):
            info = p.getJointInfo(robot_id, j, physicsClientId=cid)
            if info[2] == p.JOINT_FIXED and info[16] in welded:
                welded.add(j)
        for link in sorted(welded):
            self.disable_collision(self.table_id, robot_id, -1, link)


def _existing_file(path: str | Path, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise AssetError(f"{what} {path} not found: run the asset stages first (dvc repro) or fix the path")
    return path
