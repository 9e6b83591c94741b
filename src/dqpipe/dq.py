"""Dual-quaternion algebra of the paper's Tables I-II and Eq. 8, vectorised with numpy (float64).

Layout: a dual quaternion is an array of shape ``(..., 8)``: the primary (rotation) part
``(w, x, y, z)`` followed by the dual part ``(w, x, y, z)``. Quaternions are **scalar-first**
everywhere in this module. Poses coming from PyBullet are ``(x, y, z, w)``: the two
boundary functions :func:`from_pose` and :func:`to_pose` take and return that order, and
say so in their argument names (``quat_xyzw``). Positions are in metres.

A unit dual quaternion ``q_r + ε q_d`` describes the frame whose origin is at world position
``p`` and whose orientation is the unit quaternion ``q_r``: ``q_d = ½ p q_r``
(``p`` as the pure quaternion ``(0, p)``). The paper's Eq. 8 writes the same frame as
``q_r + ε ½ q_r q_t``, with the translation ``t`` expressed in the rotated frame:
``t = q_r* p q_r``, hence ``½ q_r q_t = ½ q_r q_r* p q_r = ½ p q_r``: the two are identical.
"""

from __future__ import annotations

import numpy as np

UNIT_TOLERANCE = 1e-6
"""Largest accepted | ‖q_r‖ − 1 | before a rotation part counts as non-unit."""
PRODUCT_TOLERANCE = 3 * UNIT_TOLERANCE
"""The same for a product of two accepted rotation parts, as :func:`diff` gives (its norm is the product of theirs,
up to (1 + t)² − 1 ≈ 2t off): what :func:`rotation_angle` and :func:`translation_distance` accept."""

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of scalar-first quaternions (Table I), broadcast over leading dims."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by + ay * bw + az * bx - ax * bz,
            aw * bz + az * bw + ax * by - ay * bx,
        ],
        axis=-1,
    )


def _qconj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _pure(v: np.ndarray) -> np.ndarray:
    """The pure quaternion (0, v) of a 3-vector."""
    return np.concatenate([np.zeros(v.shape[:-1] + (1,)), v], axis=-1)


def _as_dq(dq) -> np.ndarray:
    dq = np.asarray(dq, dtype=np.float64)
    if dq.shape[-1:] != (8,):
        raise ValueError(f"a dual quaternion has shape (..., 8), got {dq.shape}")
    return dq


def _require_unit(q: np.ndarray, what: str, tolerance: float = UNIT_TOLERANCE) -> None:
    norm = np.linalg.norm(q, axis=-1)
    bad = np.abs(norm - 1.0) > tolerance
    if np.any(bad):
        worst = float(np.max(np.abs(norm - 1.0)))
        raise ValueError(
            f"{what} is not a unit quaternion (| |q| - 1 | = {worst:.3g} > {tolerance}): normalise it first"
        )


def from_pose(position, quat_xyzw) -> np.ndarray:
    """Unit dual quaternion ``q_r + ε ½ p q_r`` of a frame.

    Args:
        position: ``(..., 3)`` origin of the frame, metres, in the reference (e.g. world) frame.
        quat_xyzw: ``(..., 4)`` its orientation as a unit quaternion in PyBullet's (x, y, z, w) order.

    Returns:
        ``(..., 8)`` dual quaternion, scalar-first parts. Equals the paper's Eq. 8 (see module doc).

    Raises:
        ValueError: the quaternion is not unit within :data:`UNIT_TOLERANCE`.
    """
    position = np.asarray(position, dtype=np.float64)
    quat_xyzw = np.asarray(quat_xyzw, dtype=np.float64)
    if position.shape[-1:] != (3,) or quat_xyzw.shape[-1:] != (4,):
        raise ValueError(f"from_pose takes (..., 3) positions and (..., 4) quaternions, got {position.shape}, {quat_xyzw.shape}")
    _require_unit(quat_xyzw, "quat_xyzw")
    lead = np.broadcast_shapes(position.shape[:-1], quat_xyzw.shape[:-1])
    q_r = np.broadcast_to(quat_xyzw[..., [3, 0, 1, 2]], lead + (4,))
    q_d = 0.5 * _qmul(_pure(np.broadcast_to(position, lead + (3,))), q_r)
    return np.concatenate([q_r, q_d], axis=-1)


def translation(dq) -> np.ndarray:
    """Metric translation ``p = 2 q_d q_r*`` (vector part), metres, ``(..., 3)``."""
    dq = _as_dq(dq)
    _require_unit(dq[..., :4], "the rotation part")
    return 2.0 * _qmul(dq[..., 4:], _qconj(dq[..., :4]))[..., 1:]


def to_pose(dq) -> tuple[np.ndarray, np.ndarray]:
    """Exact inverse of :func:`from_pose`: ``(position (..., 3) metres, quat_xyzw (..., 4))``.

    The quaternion is returned with the sign it has in ``dq`` (no canonicalisation), so that
    ``from_pose(*to_pose(dq))`` reproduces ``dq``.
    """
    dq = _as_dq(dq)
    return translation(dq), dq[..., [1, 2, 3, 0]]


def mul(a, b) -> np.ndarray:
    """Dual-quaternion product ``a ⊗ b = a_r b_r + ε (a_r b_d + a_d b_r)`` (Table II).

    As transforms, ``mul(a, b)`` applies ``b`` in the frame of ``a`` (``T_a · T_b``).
    """
    a, b = _as_dq(a), _as_dq(b)
    primary = _qmul(a[..., :4], b[..., :4])
    dual = _qmul(a[..., :4], b[..., 4:]) + _qmul(a[..., 4:], b[..., :4])
    return np.concatenate([primary, dual], axis=-1)


def conj(a) -> np.ndarray:
    """Quaternion conjugate of both parts, ``q_r* + ε q_d*`` (Table II).

    For a unit dual quaternion this is its inverse transform.
    """
    a = _as_dq(a)
    return a * np.array([1.0, -1.0, -1.0, -1.0, 1.0, -1.0, -1.0, -1.0])


def diff(a, b) -> np.ndarray:
    """Table II's difference ``conj(a) ⊗ b``: the pose of frame ``b`` seen from frame ``a``.

    Both inputs must be unit dual quaternions. The value equals ``mul(conj(a), b)``; the dual
    part is evaluated as ``½ a_r* (p_b − p_a) b_r`` (algebraically the same for unit dual
    quaternions), so that equal poses cancel exactly and give θ = 0 and d = 0, not round-off.
    """
    a, b = _as_dq(a), _as_dq(b)
    _require_unit(a[..., :4], "the rotation part of a")
    _require_unit(b[..., :4], "the rotation part of b")
    a_r_conj = _qconj(a[..., :4])
    primary = _qmul(a_r_conj, b[..., :4])
    delta_p = translation(b) - translation(a)
    dual = 0.5 * _qmul(_qmul(a_r_conj, _pure(delta_p)), b[..., :4])
    return np.concatenate(np.broadcast_arrays(primary, dual), axis=-1)


def rotation_angle(dq) -> np.ndarray:
    """Rotation angle θ of the primary part, radians in [0, π].

    θ = 2·atan2(‖Im P‖, |Re P|). The paper prints ``2·atan(‖Im P‖ / Re P)``; with ``Re`` in
    place of ``|Re|`` the two quaternions q and −q (the same rotation) give θ and 2π − θ,
    i.e. half of all rotations would read above π. The absolute value makes θ(q) = θ(−q).
    """
    dq = _as_dq(dq)
    _require_unit(dq[..., :4], "the rotation part", PRODUCT_TOLERANCE)
    return 2.0 * np.arctan2(np.linalg.norm(dq[..., 1:4], axis=-1), np.abs(dq[..., 0]))


def translation_distance(dq) -> np.ndarray:
    """The paper's d = ‖q_r* · q_d · q_r‖ (Eq. 9), in metres·½.

    For a unit dual quaternion ``q_d = ½ p q_r``, so d = ½ ‖p‖: **half** the Euclidean
    translation. Use :func:`translation` for the metric vector.
    """
    dq = _as_dq(dq)
    _require_unit(dq[..., :4], "the rotation part", PRODUCT_TOLERANCE)
    q_r = dq[..., :4]
    return np.linalg.norm(_qmul(_qmul(_qconj(q_r), dq[..., 4:]), q_r), axis=-1)
