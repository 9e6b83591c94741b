"""The paper's baseline: XYZ Euler angles and a linear distance.

Convention: **extrinsic X-Y-Z** (rotate about the fixed x, then fixed y, then fixed z axis;
R = Rz(γ)·Ry(β)·Rx(α)), equivalently intrinsic Z-Y'-X''. This is the roll-pitch-yaw triple
PyBullet's ``getEulerFromQuaternion`` returns, the simulator the authors used. Angles in
radians: α, γ in (−π, π], β in [−π/2, π/2].
"""

from __future__ import annotations

import numpy as np


def euler_xyz_from_quat_xyzw(quat_xyzw) -> np.ndarray:
    """Extrinsic XYZ Euler angles ``(..., 3)`` (radians) of unit quaternions in (x, y, z, w) order."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    x, y, z, w = np.moveaxis(q, -1, 0)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_distance(quat_a_xyzw, quat_b_xyzw) -> np.ndarray:
    """The baseline's angle error: L2 norm of the raw difference of the XYZ Euler angles, radians.

    No wrapping (this project's reading of the paper's "without movement restrictions"): two nearly
    equal orientations either side of ±π read as ~2π apart. The grasp target's roll is π, on that
    seam, so a tool at its target reads ~0 or ~2π (``benchmarks/euler_seam.py`` counts how often).
    """
    delta = euler_xyz_from_quat_xyzw(quat_b_xyzw) - euler_xyz_from_quat_xyzw(quat_a_xyzw)
    return np.linalg.norm(delta, axis=-1)


def wrapped_euler_distance(quat_a_xyzw, quat_b_xyzw) -> np.ndarray:
    """The same Euler angles without the seam: the L2 norm of their difference with each component wrapped to
    (−π, π], radians (``reward: euler_wrapped``). Not the geodesic angle: still three angles of different
    meaning added as one vector, which is the Euler baseline's other weakness. Near gimbal lock (pitch ±π/2, far
    from the tool-down target's 0) roll and yaw trade places, and two nearly equal orientations can still read
    far apart."""
    delta = euler_xyz_from_quat_xyzw(quat_b_xyzw) - euler_xyz_from_quat_xyzw(quat_a_xyzw)
    return np.linalg.norm(np.angle(np.exp(1j * delta)), axis=-1)


def linear_distance(position_a, position_b) -> np.ndarray:
    """Euclidean distance between two positions (metres), ``(...,)``."""
    return np.linalg.norm(np.asarray(position_b, np.float64) - np.asarray(position_a, np.float64), axis=-1)
