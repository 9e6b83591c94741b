"""UR5e forward and closed-form inverse kinematics, in pure numpy (no PyBullet).

Units: metres and radians. Transforms are ``(..., 4, 4)`` float64 homogeneous matrices, named
``A_FROM_B`` (or ``a_from_b``) for the pose of frame B expressed in frame A, so that
``p_a = A_FROM_B @ p_b`` and ``a_from_c = a_from_b @ b_from_c``.

Frames:

* **DH base** (frame 0): the UR controller's "Base" frame; z up along joint 1, x pointing away
  from the cable side. ``forward`` returns poses in this frame and ``inverse`` expects them in it.
* **DH frame 6**: the UR controller's tool flange frame (z out of the flange face). With no
  ``tool`` given, ``forward`` returns ``dh_base_from_dh6``.
* **URDF frames** (airo-models ``ur5e.urdf``, as loaded by PyBullet): the URDF root link
  ``base_link`` is the DH base turned by pi about z (REP-103, x forward), see
  :data:`URDF_BASE_LINK_FROM_DH_BASE`; ``tool0`` coincides with DH frame 6 and the ROS
  ``flange`` link (x out of the flange face) is DH frame 6 rotated, see
  :data:`DH6_FROM_URDF_TOOL0` and :data:`DH6_FROM_URDF_FLANGE`. ``test_kinematics.py`` checks
  all three against PyBullet.

To compare with the simulation: ``world_from_tool0 = world_from_base_link @
URDF_BASE_LINK_FROM_DH_BASE @ forward(q)``, where ``world_from_base_link`` is the robot's base
pose in PyBullet. A gripper TCP is a ``tool`` argument: ``tool = dh6_from_tcp``, e.g.
``DH6_FROM_URDF_TOOL0 @ tool0_from_tcp``.

The joint vector ``q`` is ``(shoulder_pan, shoulder_lift, elbow, wrist_1, wrist_2, wrist_3)``,
the URDF's revolute joints in chain order; the DH joint angles equal the URDF joint positions
(no offsets, no sign flips).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DHParameters",
    "JointLimits",
    "UR5E_DH",
    "UR5E_JOINT_LIMITS",
    "UR5E_JOINT_NAMES",
    "URDF_BASE_LINK_FROM_DH_BASE",
    "DH6_FROM_URDF_TOOL0",
    "DH6_FROM_URDF_FLANGE",
    "forward",
    "inverse",
    "all_solutions",
    "invert_transform",
    "pose_error",
]

TWO_PI = 2.0 * math.pi
_COS_SLACK = 1e-6  # how far past +-1 a computed cosine may be and still count as +-1


@dataclasses.dataclass(frozen=True)
class DHParameters:
    """Standard (distal) Denavit-Hartenberg parameters of a 6-joint arm.

    Joint i's transform is ``Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``. Lengths in metres, angles in
    radians. :func:`inverse` assumes the UR family's geometry: ``a1 = a4 = a5 = a6 = 0``,
    ``d2 = d3 = 0`` and ``alpha = (pi/2, 0, 0, pi/2, -pi/2, 0)`` (UR3e/UR5e/UR10e differ only in
    the lengths).
    """

    d: tuple[float, float, float, float, float, float]
    a: tuple[float, float, float, float, float, float]
    alpha: tuple[float, float, float, float, float, float]


@dataclasses.dataclass(frozen=True)
class JointLimits:
    """Lower and upper joint position limits (radians), one pair per joint in chain order."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]


#: UR5e nominal DH parameters (Universal Robots' published values).
UR5E_DH = DHParameters(
    d=(0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996),
    a=(0.0, -0.425, -0.3922, 0.0, 0.0, 0.0),
    alpha=(math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0),
)

#: Joint limits of airo-models' ``ur5e.urdf``: +-2 pi for every joint but the elbow (+-pi).
UR5E_JOINT_LIMITS = JointLimits(
    lower=(-TWO_PI, -TWO_PI, -math.pi, -TWO_PI, -TWO_PI, -TWO_PI),
    upper=(TWO_PI, TWO_PI, math.pi, TWO_PI, TWO_PI, TWO_PI),
)

#: The URDF's revolute joints, in the order of ``q``.
UR5E_JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)


def _read_only(matrix: NDArray[np.float64]) -> NDArray[np.float64]:
    matrix.setflags(write=False)
    return matrix


#: Pose of the DH base frame in the URDF root link ``base_link``: a rotation of pi about z
#: (``base_link`` follows REP-103, x forward; the UR controller's base has x backwards).
#: Also equals the URDF's ``base_link_inertia`` and ``base`` links' pose in ``base_link``.
URDF_BASE_LINK_FROM_DH_BASE = _read_only(
    np.array([[-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
)

#: Pose of the URDF ``tool0`` link in DH frame 6: the identity (``tool0`` *is* the UR tool flange
#: frame, z out of the flange face).
DH6_FROM_URDF_TOOL0 = _read_only(np.eye(4))

#: Pose of the URDF ``flange`` link (ROS convention: x out of the flange face) in DH frame 6:
#: same origin, axes (x, y, z)_flange = (z, x, y)_dh6.
DH6_FROM_URDF_FLANGE = _read_only(
    np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
)


def invert_transform(a_from_b: ArrayLike) -> NDArray[np.float64]:
    """Inverse ``b_from_a`` of rigid transforms ``(..., 4, 4)``, exact for rotations (R^T)."""
    a_from_b = np.asarray(a_from_b, dtype=np.float64)
    rotation_t = np.swapaxes(a_from_b[..., :3, :3], -1, -2)
    b_from_a = np.zeros_like(a_from_b)
    b_from_a[..., :3, :3] = rotation_t
    b_from_a[..., :3, 3] = -np.einsum("...ij,...j->...i", rotation_t, a_from_b[..., :3, 3])
    b_from_a[..., 3, 3] = 1.0
    return b_from_a


def pose_error(a: ArrayLike, b: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Position (metres) and rotation-angle (radians) distance between two poses ``(..., 4, 4)``.

    Both must be in the same frame. The angle comes from the chordal distance, which stays
    accurate near zero (unlike ``arccos`` of the trace).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    position_error = np.linalg.norm(a[..., :3, 3] - b[..., :3, 3], axis=-1)
    chord = np.linalg.norm(a[..., :3, :3] - b[..., :3, :3], axis=(-2, -1)) / (2.0 * math.sqrt(2.0))
    rotation_error = 2.0 * np.arcsin(np.clip(chord, 0.0, 1.0))
    return position_error, rotation_error


def _dh_transform(theta: NDArray[np.float64], d: float, a: float, alpha: float) -> NDArray[np.float64]:
    """``Rz(theta) Tz(d) Tx(a) Rx(alpha)`` for an array of angles: shape ``theta.shape + (4, 4)``."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    # Exact zeros for the UR's right angles, so that e.g. cos(pi/2) = 6e-17 leaves no residue.
    ca, sa = (0.0 if abs(ca) < 1e-15 else ca), (0.0 if abs(sa) < 1e-15 else sa)
    out = np.zeros(theta.shape + (4, 4))
    out[..., 0, 0] = ct
    out[..., 0, 1] = -st * ca
    out[..., 0, 2] = st * sa
    out[..., 0, 3] = a * ct
    out[..., 1, 0] = st
    out[..., 1, 1] = ct * ca
    out[..., 1, 2] = -ct * sa
    out[..., 1, 3] = a * st
    out[..., 2, 1] = sa
    out[..., 2, 2] = ca
    out[..., 2, 3] = d
    out[..., 3, 3] = 1.0
    return out


def _check_tool(tool: ArrayLike | None) -> NDArray[np.float64] | None:
    if tool is None:
        return None
    tool = np.asarray(tool, dtype=np.float64)
    if tool.shape != (4, 4):
        raise ValueError(f"tool must be a 4x4 transform dh6_from_tool, got shape {tool.shape}")
    return tool


def forward(q: ArrayLike, tool: ArrayLike | None = None, dh: DHParameters = UR5E_DH) -> NDArray[np.float64]:
    """Pose of DH frame 6 (or of a tool) in the DH base frame, for joint positions ``q``.

    Args:
        q: joint positions in radians, shape ``(..., 6)``; any leading batch shape.
        tool: optional fixed ``(4, 4)`` pose of a tool frame in DH frame 6 (``dh6_from_tool``),
            e.g. :data:`DH6_FROM_URDF_FLANGE`. ``None`` gives DH frame 6 itself.
        dh: the arm's DH parameters.

    Returns:
        ``(..., 4, 4)`` float64 ``dh_base_from_dh6`` (or ``dh_base_from_tool``).
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (6,):
        raise ValueError(f"q must have shape (..., 6), got {q.shape}")
    pose = _dh_transform(q[..., 0], dh.d[0], dh.a[0], dh.alpha[0])
    for i in range(1, 6):
        pose = pose @ _dh_transform(q[..., i], dh.d[i], dh.a[i], dh.alpha[i])
    tool = _check_tool(tool)
    if tool is not None:
        pose = pose @ tool
    return pose


def _wrap_to_limits(
    solutions: NDArray[np.float64], q_reference: NDArray[np.float64], limits: JointLimits
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Shift each joint of ``solutions (n, 6)`` by a multiple of 2 pi, within the limits, closest
    to ``q_reference``. Returns the shifted solutions and a mask of rows that fit the limits."""
    lower = np.asarray(limits.lower, dtype=np.float64)
    upper = np.asarray(limits.upper, dtype=np.float64)
    slack = 1e-9  # an angle computed as exactly +-pi must not fall out of +-pi limits by rounding
    # Lowest representative at or above the lower limit, then every 2 pi step that still fits.
    base = lower + np.mod(solutions - lower, TWO_PI)
    # Also one step below: np.mod may have rounded a value just under a 2 pi boundary up to it.
    steps = np.arange(-1, int(np.max(np.floor((upper - lower) / TWO_PI + 1e-12))) + 1) * TWO_PI
    candidates = base[..., None] + steps  # (n, 6, k)
    fits = (candidates >= lower[:, None] - slack) & (candidates <= upper[:, None] + slack)
    distance = np.where(fits, np.abs(candidates - q_reference[:, None]), np.inf)
    best = np.argmin(distance, axis=-1)
    wrapped = np.take_along_axis(candidates, best[..., None], axis=-1)[..., 0]
    valid = np.all(np.isfinite(np.take_along_axis(distance, best[..., None], axis=-1)[..., 0]), axis=-1)
    return wrapped, valid


def _dh1_from_dh4(
    dh_base_from_dh6: NDArray[np.float64], q1: ArrayLike, q5: ArrayLike, q6: ArrayLike, dh: DHParameters
) -> NDArray[np.float64]:
    """Pose of DH frame 4 in DH frame 1 that the target implies, given q1, q5 and q6 (broadcast)."""
    q1, q5, q6 = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (q1, q5, q6)))
    dh1_from_dh6 = invert_transform(_dh_transform(q1, dh.d[0], dh.a[0], dh.alpha[0])) @ dh_base_from_dh6
    dh4_from_dh6 = _dh_transform(q5, dh.d[4], dh.a[4], dh.alpha[4]) @ _dh_transform(q6, dh.d[5], dh.a[5], dh.alpha[5])
    return dh1_from_dh6 @ invert_transform(dh4_from_dh6)


def _nearest_reachable_singular_q6(
    dh_base_from_dh6: NDArray[np.float64], q1: float, q5: float, q6_current: float, dh: DHParameters
) -> float | None:
    """At a wrist singularity, the q6 nearest to ``q6_current`` for which the elbow reaches.

    With q5 = 0 or pi, joints 2, 3, 4 and 6 are parallel, and turning q6 moves frame 4's origin
    on a circle of radius d5 in the arm's plane: ``p(q6) = c + cos(q6) u + sin(q6) v``. The elbow
    reaches where ``(|a2| - |a3|)^2 <= |p|^2 <= (|a2| + |a3|)^2``, an interval of
    ``|q6 - gamma|`` that this clamps ``q6_current`` into. None if no q6 reaches.
    """
    a2, a3 = abs(dh.a[1]), abs(dh.a[2])
    probe = _dh1_from_dh4(dh_base_from_dh6, q1, q5, np.array([0.0, math.pi / 2, math.pi]), dh)[:, :2, 3]
    centre = 0.5 * (probe[0] + probe[2])
    u, v = probe[0] - centre, probe[1] - centre
    along_u, along_v = float(centre @ u), float(centre @ v)
    swing = math.hypot(along_u, along_v)
    if swing < 1e-15:
        return None  # |p| does not depend on q6: q6_current works if anything does
    offset = float(centre @ centre + u @ u)
    gamma = math.atan2(along_v, along_u)
    # |p|^2 = offset + 2 swing cos(q6 - gamma)
    cos_max = ((a2 + a3) ** 2 - offset) / (2.0 * swing)
    cos_min = ((a2 - a3) ** 2 - offset) / (2.0 * swing)
    if cos_max < -1.0 - _COS_SLACK or cos_min > 1.0 + _COS_SLACK:
        return None
    delta_min = math.acos(min(max(cos_max, -1.0), 1.0))  # |q6 - gamma| >= this (not too far)
    delta_max = math.acos(min(max(cos_min, -1.0), 1.0))  # |q6 - gamma| <= this (not too near)
    delta = math.remainder(q6_current - gamma, TWO_PI)
    clamped = math.copysign(min(max(abs(delta), delta_min), delta_max), delta)
    return q6_current + (clamped - delta)


def _branch_solutions(
    dh_base_from_dh6: NDArray[np.float64], q6_when_singular: float, dh: DHParameters, wrist_singularity_eps: float
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The 8 analytic branches (shoulder x wrist x elbow) as ``(8, 6)``; NaN rows are unreachable.
    Also returns which rows sit at a wrist singularity (their q6 is ``q6_when_singular``).

    The standard UR solution (K. Hawkins, "Analytic inverse kinematics for the Universal Robots
    UR-5/UR-10 arms", 2013), evaluated for all branches at once.
    """
    d4, d6 = dh.d[3], dh.d[5]
    a2, a3 = dh.a[1], dh.a[2]
    rotation = dh_base_from_dh6[:3, :3]
    p06 = dh_base_from_dh6[:3, 3]

    # Shoulder (q1): the wrist centre p05 lies in a plane at distance d4 from the base z axis.
    p05 = p06 - d6 * rotation[:, 2]
    radius_sq = p05[0] * p05[0] + p05[1] * p05[1]
    if radius_sq <= d4 * d4:
        return np.full((8, 6), np.nan), np.zeros(8, dtype=bool)
    # atan2 rather than acos(d4 / r): accurate also where the wrist centre nears the cylinder.
    phi = math.atan2(math.sqrt(radius_sq - d4 * d4), d4)
    psi = math.atan2(p05[1], p05[0])
    q1 = psi + math.pi / 2 + np.array([phi, phi, phi, phi, -phi, -phi, -phi, -phi])
    s1, c1 = np.sin(q1), np.cos(q1)

    # Wrist 2 (q5): cos from the flange position along the shoulder's normal, |sin| from the
    # orientation (x = s5 c6, y = s5 s6), so that q5 stays accurate near 0 and pi.
    cos_q5 = (p06[0] * s1 - p06[1] * c1 - d4) / d6
    x = rotation[0, 0] * s1 - rotation[1, 0] * c1
    y = -rotation[0, 1] * s1 + rotation[1, 1] * c1
    # Rounding can push a cosine just past +-1 at the workspace edge: clamp within a slack and
    # let the FK check in ``all_solutions`` reject anything that then misses the target.
    cos_q5 = np.where(np.abs(cos_q5) <= 1.0 + _COS_SLACK, np.clip(cos_q5, -1.0, 1.0), np.nan)
    q5 = np.arctan2(np.hypot(x, y), cos_q5) * np.array([1, 1, -1, -1, 1, 1, -1, -1])
    s5 = np.sin(q5)

    # Wrist 3 (q6): undetermined when s5 = 0 (joints 4 and 6 align); keep the current q6 then.
    singular = np.abs(s5) < wrist_singularity_eps
    sign5 = np.where(s5 < 0, -1.0, 1.0)
    q6 = np.where(singular, q6_when_singular, np.arctan2(sign5 * y, sign5 * x))

    # Planar 3R (q2, q3, q4): frame 1 to frame 4.
    dh1_from_dh4 = _dh1_from_dh4(dh_base_from_dh6, q1, q5, q6, dh)
    # Joints 2 and 3 turn about z1, so frame 4's origin moves in frame 1's xy plane (z1 = d4).
    px, py = dh1_from_dh4[:, 0, 3], dh1_from_dh4[:, 1, 3]
    cos_q3 = (px * px + py * py - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
    cos_q3 = np.where(np.abs(cos_q3) <= 1.0 + _COS_SLACK, np.clip(cos_q3, -1.0, 1.0), np.nan)
    q3 = np.arccos(cos_q3) * np.array([1, -1, 1, -1, 1, -1, 1, -1])
    q2 = np.arctan2(py, px) - np.arctan2(a3 * np.sin(q3), a2 + a3 * np.cos(q3))
    dh3_from_dh1 = invert_transform(
        _dh_transform(q2, dh.d[1], a2, dh.alpha[1]) @ _dh_transform(q3, dh.d[2], a3, dh.alpha[2])
    )
    dh3_from_dh4 = dh3_from_dh1 @ dh1_from_dh4
    q4 = np.arctan2(dh3_from_dh4[:, 1, 0], dh3_from_dh4[:, 0, 0])
    return np.stack([q1, q2, q3, q4, q5, q6], axis=-1), singular


def all_solutions(
    target: ArrayLike,
    q_current: ArrayLike,
    tool: ArrayLike | None = None,
    joint_limits: JointLimits = UR5E_JOINT_LIMITS,
    dh: DHParameters = UR5E_DH,
    wrist_singularity_eps: float = 1e-10,
    tolerance: float = 1e-9,
    duplicate_tolerance: float = 1e-9,
) -> NDArray[np.float64]:
    """Every closed-form IK solution within the joint limits, nearest to ``q_current`` first.

    Args:
        target: ``(4, 4)`` pose of the tool (DH frame 6 when ``tool`` is None) in the DH base frame.
        q_current: ``(6,)`` current joint positions (radians): each joint of each solution is
            shifted by multiples of 2 pi to the value within ``joint_limits`` nearest to it, and
            at a wrist singularity (``|sin q5| < wrist_singularity_eps``) q6 keeps its value
            (or, where the elbow cannot reach with that q6, the nearest q6 with which it can).
        tool: optional ``(4, 4)`` ``dh6_from_tool``, as in :func:`forward`.
        joint_limits: radians; solutions that no 2 pi shift brings inside are dropped.
        dh: the arm's DH parameters (UR-family geometry).
        wrist_singularity_eps: below this ``|sin q5|`` the wrist is treated as singular.
        tolerance: solutions whose forward kinematics misses the target by more than this
            (metres, and radians of rotation) are dropped: this guards the clamped ``arccos``
            at the edge of the workspace.
        duplicate_tolerance: solutions closer than this (radians, every joint) count as one.

    Returns:
        ``(n, 6)`` float64, ``0 <= n <= 8``, distinct, sorted by Euclidean joint distance to
        ``q_current``. At a wrist singularity (q5 = 0 or pi) the solutions form a continuum;
        this returns the members with q6 = ``q_current[5]`` (see above).
    """
    target = np.asarray(target, dtype=np.float64)
    if target.shape != (4, 4):
        raise ValueError(f"target must be a 4x4 transform, got shape {target.shape}")
    q_current = np.asarray(q_current, dtype=np.float64)
    if q_current.shape != (6,):
        raise ValueError(f"q_current must have shape (6,), got {q_current.shape}")
    tool = _check_tool(tool)
    dh_base_from_dh6 = target if tool is None else target @ invert_transform(tool)

    def admissible(
        q6_when_singular: float,
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64]]:
        """Solutions within limits that hit the target, which of them are singular, and the
        distinct (q1, q5) of the singular branches before filtering."""
        raw, singular = _branch_solutions(dh_base_from_dh6, q6_when_singular, dh, wrist_singularity_eps)
        singular_branches = np.unique(np.round(raw[singular & ~np.isnan(raw[:, 4])][:, [0, 4]], 12), axis=0)
        finite = np.all(np.isfinite(raw), axis=-1)
        wrapped, fits = _wrap_to_limits(raw[finite], q_current, joint_limits)
        wrapped, singular = wrapped[fits], singular[finite][fits]
        position_error, rotation_error = pose_error(forward(wrapped, dh=dh), dh_base_from_dh6)
        hits = (position_error <= tolerance) & (rotation_error <= tolerance)
        return wrapped[hits], singular[hits], singular_branches

    solutions, singular, singular_branches = admissible(float(q_current[5]))
    if singular_branches.size and not np.any(singular):
        # At a wrist singularity q6 = q_current[5] can leave the elbow out of reach: then take,
        # for each singular shoulder branch, the nearest q6 with which it reaches.
        for q1, q5 in singular_branches:
            q6 = _nearest_reachable_singular_q6(dh_base_from_dh6, q1, q5, float(q_current[5]), dh)
            if q6 is not None:
                extra, extra_singular, _ = admissible(q6)
                solutions = np.concatenate([solutions, extra[extra_singular]])

    solutions = solutions[np.argsort(np.sum((solutions - q_current) ** 2, axis=-1), kind="stable")]
    # Branches coincide at singularities (e.g. q5 = +-0): keep the first of each group.
    gap = np.max(np.abs(solutions[:, None, :] - solutions[None, :, :]), axis=-1)
    duplicate = np.any(np.tril(gap < duplicate_tolerance, k=-1), axis=1)
    return solutions[~duplicate]


def inverse(
    target: ArrayLike,
    q_current: ArrayLike,
    tool: ArrayLike | None = None,
    joint_limits: JointLimits = UR5E_JOINT_LIMITS,
    dh: DHParameters = UR5E_DH,
    wrist_singularity_eps: float = 1e-10,
    tolerance: float = 1e-9,
    max_joint_step: float | None = None,
) -> NDArray[np.float64] | None:
    """Joint positions (radians, ``(6,)``) that put the tool at ``target``, nearest to ``q_current``.

    Closed form, so it never fails on a reachable pose and never flips the arm to another
    branch while a nearer one exists. ``target`` is the ``(4, 4)`` pose of the tool (DH frame 6
    when ``tool`` is None) in the DH base frame. Returns ``None`` when no solution within
    ``joint_limits`` reaches it, or, with ``max_joint_step`` (radians), when every solution moves
    some joint further than that from ``q_current`` (the nearest solution can be on another branch,
    or far away next to a singularity). See :func:`all_solutions` for the other arguments.
    """
    solutions = all_solutions(target, q_current, tool, joint_limits, dh, wrist_singularity_eps, tolerance)
    if max_joint_step is not None and solutions.shape[0]:
        steps = np.max(np.abs(solutions - np.asarray(q_current, dtype=np.float64)), axis=-1)
        solutions = solutions[steps <= max_joint_step]
    return solutions[0].copy() if solutions.shape[0] else None
