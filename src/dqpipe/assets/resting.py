"""Resting pose and footprint of a converted object: the drop test that finds how it lies on the table,
and the footprint features the grasp target needs (principal yaw, rotational symmetry).

Frames: the resting pose is a yaw-free rotation object → world (table normal = world +z); any yaw about
world z may be added on top of it without changing its stability. Quaternions are PyBullet's (x, y, z, w).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pybullet as p

from dqpipe.config import ContactParams
from dqpipe.physics import TIME_STEP_S

# ----------------------------------------------------------------------------------------------
# Resting pose: drop test
# ----------------------------------------------------------------------------------------------


SIM_HZ = 1.0 / TIME_STEP_S

# Candidate start orientations (x, y, z, w), the scan's upright first: the six faces of a box down.
_S = math.sqrt(0.5)
DROP_CANDIDATES_XYZW: tuple[tuple[str, tuple[float, float, float, float]], ...] = (
    ("upright", (0.0, 0.0, 0.0, 1.0)),
    ("x+90", (_S, 0.0, 0.0, _S)),
    ("x-90", (-_S, 0.0, 0.0, _S)),
    ("y+90", (0.0, _S, 0.0, _S)),
    ("y-90", (0.0, -_S, 0.0, _S)),
    ("x180", (1.0, 0.0, 0.0, 0.0)),
)


@dataclasses.dataclass(frozen=True)
class DropResult:
    """One drop test: where the object came to rest (COM position in the world, yaw-free orientation)."""

    candidate: str
    settled: bool
    quat_xyzw: tuple[float, float, float, float]
    com_height_m: float
    lowest_m: float
    hold_drift_m: float
    hold_drift_rad: float
    stable: bool


def remove_yaw_xyzw(quat_xyzw: Sequence[float]) -> tuple[float, float, float, float]:
    """The tilt part of a rotation: q = twist_z ⊗ tilt, tilt about a horizontal axis (swing-twist)."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    n = math.hypot(w, z)
    if n < 1e-9:  # upside-down by a half turn about a horizontal axis: already yaw-free
        return (x, y, z, w)
    tw, tz = w / n, z / n  # twist about world z
    # tilt = conj(twist) ⊗ q
    qt = (tw * x + tz * y, tw * y - tz * x, tw * z - tz * w, tw * w + tz * z)
    q = np.array(qt)
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return tuple(float(v) for v in q)


def rotate_points(quat_xyzw: Sequence[float], points: np.ndarray) -> np.ndarray:
    r = np.array(p.getMatrixFromQuaternion(list(quat_xyzw))).reshape(3, 3)
    return points @ r.T


def _angle_between(q1: Sequence[float], q2: Sequence[float]) -> float:
    d = abs(float(np.dot(np.asarray(q1) / np.linalg.norm(q1), np.asarray(q2) / np.linalg.norm(q2))))
    return 2.0 * math.acos(min(1.0, d))


def drop_test(
    urdf_path: Path,
    hull_points: np.ndarray,
    *,
    drop_seconds: float,
    drop_height_m: float,
    contact: ContactParams,
    hold_seconds: float = 1.0,
    settle_linear_mps: float = 0.005,
    settle_angular_radps: float = 0.05,
    sink_tolerance_m: float = 0.002,
    hold_tolerance_m: float = 0.001,
    hold_tolerance_rad: float = 0.02,
    candidates=DROP_CANDIDATES_XYZW,
) -> tuple[DropResult, list[DropResult]]:
    """Drop the object on a plane (the table top, z = 0) from each candidate orientation; pick a rest.

    Each drop starts ``drop_height_m`` above the object's lowest point and runs ``drop_seconds`` at
    240 Hz. It has *settled* when linear and angular speeds are below ``settle_*``. It is then re-placed
    exactly at its yaw-free resting pose with zero velocity (as the env will place it) and held for
    ``hold_seconds``: it is *stable* if it drifts less than ``hold_tolerance_*`` and never sinks below
    ``-sink_tolerance_m``. The scan's upright wins if stable; otherwise the stable candidate with the
    lowest COM; if none is stable, the one with the least drift (``stable`` false). ``hull_points``:
    collision vertices, object frame (m), used for the lowest point.
    """
    cid = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setTimeStep(1.0 / SIM_HZ, physicsClientId=cid)
        plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid), physicsClientId=cid)
        p.changeDynamics(
            plane, -1, lateralFriction=contact.lateral_friction, rollingFriction=contact.rolling_friction,
            spinningFriction=contact.spinning_friction, restitution=contact.restitution, physicsClientId=cid,
        )
        body = p.loadURDF(str(urdf_path), flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        # PyBullet's base pose is the inertial frame, which it turns to the principal axes of the
        # inertia: convert to and from the URDF link frame (whose origin is the same point, the COM).
        local_xyzw = p.getDynamicsInfo(body, -1, physicsClientId=cid)[4]
        _, local_inv = p.invertTransform([0, 0, 0], local_xyzw)

        def set_link_pose(xyz, quat):
            _, q = p.multiplyTransforms([0, 0, 0], quat, [0, 0, 0], local_xyzw)
            p.resetBasePositionAndOrientation(body, list(xyz), q, physicsClientId=cid)
            p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=cid)

        def link_pose():
            pos, q = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            return pos, p.multiplyTransforms([0, 0, 0], q, [0, 0, 0], local_inv)[1]

        def lowest(quat, z):
            return float(np.min(rotate_points(quat, hull_points)[:, 2]) + z)

        def run(steps):
            low = math.inf
            for _ in range(steps):
                p.stepSimulation(physicsClientId=cid)
                pos, quat = link_pose()
                low = min(low, lowest(quat, pos[2]))
            return low

        results = []
        for name, start in candidates:
            z0 = -lowest(start, 0.0) + drop_height_m
            set_link_pose([0, 0, z0], start)
            run(max(1, round(drop_seconds * SIM_HZ)))  # the impact may dip transiently: not judged
            lin, ang = p.getBaseVelocity(body, physicsClientId=cid)
            settled = np.linalg.norm(lin) < settle_linear_mps and np.linalg.norm(ang) < settle_angular_radps
            pos, quat = link_pose()
            low = lowest(quat, pos[2])
            rest = remove_yaw_xyzw(quat)
            # Hold test: exactly as a user will place it.
            set_link_pose([0, 0, pos[2]], rest)
            hold_low = run(max(1, round(hold_seconds * SIM_HZ)))
            pos2, quat2 = link_pose()
            drift = float(np.linalg.norm(np.subtract(pos2, [0, 0, pos[2]])))
            drift_rad = _angle_between(quat2, rest)
            stable = (
                bool(settled)
                and drift < hold_tolerance_m
                and drift_rad < hold_tolerance_rad
                and min(low, hold_low) >= -sink_tolerance_m
            )
            result = DropResult(name, bool(settled), rest, float(pos[2]), hold_low, drift, drift_rad, stable)
            results.append(result)
            if stable and name == candidates[0][0]:
                return result, results
        stable = [r for r in results if r.stable]
        if stable:
            return min(stable, key=lambda r: r.com_height_m), results
        return min(results, key=lambda r: r.hold_drift_m + 0.05 * r.hold_drift_rad), results
    finally:
        p.disconnect(physicsClientId=cid)


# ----------------------------------------------------------------------------------------------
# Grasp-target features in the resting pose
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Footprint:
    """The object's shadow on the table in its resting pose (object at yaw 0), world-axis-aligned.

    principal_yaw_rad: angle about +z from world x to the footprint's long axis, in (-pi/2, pi/2]; for a
      four-fold footprint (a square), the direction of one of its sides, in (-pi/4, pi/4].
    symmetry: 'continuous' (near-circular), 4 (unchanged by a quarter turn), 2 (by a half turn), or 1.
    iou_half_turn / iou_quarter_turn / iou_min_turns: overlap of the footprint with itself turned by 180° /
    90° / the worst of 30°, 45°, 60°, 90° (about its area centroid): the evidence for ``symmetry``.
    """

    principal_yaw_rad: float
    symmetry: str | int
    extent_major_m: float
    extent_minor_m: float
    iou_half_turn: float
    iou_quarter_turn: float
    iou_min_turns: float


def _occupancy(xy: np.ndarray, half: float, cells: int) -> np.ndarray:
    idx = np.clip(((xy + half) / (2 * half) * cells).astype(int), 0, cells - 1)
    grid = np.zeros((cells, cells), dtype=bool)
    grid[idx[:, 0], idx[:, 1]] = True
    # Closing by one cell fills the gaps between sampled points.
    pad = np.pad(grid, 1)
    dil = pad.copy()
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            dil |= np.roll(np.roll(pad, dx, 0), dy, 1)
    ero = dil.copy()
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            ero &= np.roll(np.roll(dil, dx, 0), dy, 1)
    return ero[1:-1, 1:-1]


def footprint(points_rest: np.ndarray, cells: int = 96, continuous_iou: float = 0.9, half_turn_iou: float = 0.9) -> Footprint:
    """Footprint features of surface points ``points_rest`` (object in its resting orientation, m)."""
    xy = points_rest[:, :2]
    half = float(np.max(np.abs(xy - xy.mean(axis=0)))) * 1.5 + 1e-6
    base = xy - xy.mean(axis=0)
    grid = _occupancy(base, half, cells)
    # Re-centre on the area centroid, the centre of any symmetry of the shape.
    centres = (np.argwhere(grid) + 0.5) / cells * (2 * half) - half
    base = base - centres.mean(axis=0)
    grid = _occupancy(base, half, cells)
    area_xy = (np.argwhere(grid) + 0.5) / cells * (2 * half) - half

    cell = 2 * half / cells

    def iou(angle):
        c, s = math.cos(angle), math.sin(angle)
        turned = _occupancy(base @ np.array([[c, s], [-s, c]]), half, cells)
        return float((grid & turned).sum() / max(1, (grid | turned).sum()))

    iou_half, iou_quarter = iou(math.pi), iou(math.pi / 2)
    iou_min = min(iou(math.radians(a)) for a in (30, 45, 60, 90))
    if iou_min >= continuous_iou:
        symmetry: str | int = "continuous"
    elif iou_quarter >= half_turn_iou and iou_half >= half_turn_iou:
        symmetry = 4
    elif iou_half >= half_turn_iou:
        symmetry = 2
    else:
        symmetry = 1

    if symmetry == 4:
        # A square's covariance is isotropic, so its eigenvectors point anywhere (a diagonal, say): take
        # the side direction instead, the yaw whose bounding box is smallest.
        yaws = np.radians(np.arange(-45.0, 45.0, 0.5))
        areas = [np.ptp(area_xy @ [math.cos(a), math.sin(a)]) * np.ptp(area_xy @ [-math.sin(a), math.cos(a)]) for a in yaws]
        yaw = float(yaws[int(np.argmin(areas))])
        major = np.array([math.cos(yaw), math.sin(yaw)])
    else:
        evals, evecs = np.linalg.eigh(np.cov(area_xy.T))
        major = evecs[:, np.argmax(evals)]
        yaw = math.atan2(major[1], major[0])
        if yaw <= -math.pi / 2:
            yaw += math.pi
        elif yaw > math.pi / 2:
            yaw -= math.pi
    along = area_xy @ major
    across = area_xy @ np.array([-major[1], major[0]])
    return Footprint(
        yaw, symmetry, float(np.ptp(along) + cell), float(np.ptp(across) + cell), iou_half, iou_quarter, iou_min
    )


