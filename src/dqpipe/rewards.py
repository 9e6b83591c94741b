"""The rewards: a pose-error *representation* (``reward``) times a reward *form* (``reward_form``).

Representations (how θ and d are measured between the tool-centre point (TCP) and the target):

- ``dq`` (the paper's): θ is the rotation angle and d the translation distance of the
  dual-quaternion difference ``conj(q_tcp) ⊗ q_target`` (``dqpipe.dq``). θ is the geodesic angle
  in [0, π]; d = ‖q_r*·q_d·q_r‖ is **half** the Euclidean distance, exactly as the paper writes it.
- ``euler`` (the paper's baseline): θ is the L2 norm of the raw difference of extrinsic-XYZ Euler
  angles (no wrapping: ~2π for two nearly equal orientations either side of the roll seam, up to 3π
  in all, since pitch spans only [−π/2, π/2]) and d the Euclidean distance, in metres.

Forms (what is paid from the errors E(t) = λr·θ_t + λd·d_t of this step and the last):

- ``eq9`` (the paper's Eq. 9):

      r_t = +η·tanh(1 / E(t))   if θ and d both shrank
      r_t = −η·tanh(1 / E(t))   otherwise.

  "Shrank" means by more than ``improvement_tolerance`` (θ in rad, d in the representation's
  length unit): a step that does not move the tool (an IK refusal, a blocked arm) otherwise makes
  the sign a coin flip on physics jitter. With the tolerance at 0 this is Eq. 9 to the letter.
- ``progress`` (ours): r_t = k·(E(t−1) − E(t)) − c·[an arm or gripper link touched the table],
  potential-based shaping (Ng, Harada & Russell 1999) with potential −k·E, and a contact cost c
  (``contact_penalty``). Without contacts an episode's undiscounted return is k·(E(0) − E(T)): the
  reduction of the weighted final error that Table III measures. Standing still earns 0, not a
  lottery, and ending an episode early never pays more than finishing the approach. The contact cost
  exists because a finger pressed on the table blocks the arm and makes the next steps' motion
  unpredictable; pre-training runs without it drifted into such contacts (and away from the target).
  Eq. 9 as printed has no contact term, so ``eq9`` ignores contacts.

  Optionally − w·E(t) (``error_cost``, default 0): a cost of the error that remains after the step.
  Why: with discount γ, r = Φ(s') − Φ(s) (Φ = −k·E) equals the shaping term γΦ(s') − Φ(s), which changes
  no policy's ranking, plus −(1 − γ)·k·E(s'). So the only thing that makes a SAC agent prefer *being at*
  the target over hovering near it is a per-step cost of (1 − γ)·k·E: 0.3·E at γ = 0.99 and k = 30,
  worth 0.01 per step for 1 cm under ``euler``'s d (0.005 under ``dq``'s, half the distance), below the
  entropy term's noise. ``error_cost`` adds w to that weight;
  a lower ``sac.gamma`` raises it too (and shortens the horizon the critic must learn).

Poses are given in one common frame (the robot base frame in the env): positions in metres,
quaternions in PyBullet's (x, y, z, w) order. These are pure functions; the task keeps the
previous errors.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from dqpipe import dq
from dqpipe.config import REWARD_FORMS, REWARDS, RewardParams
from dqpipe.errors import ConfigError
from dqpipe.euler import euler_distance, linear_distance, wrapped_euler_distance


@dataclasses.dataclass(frozen=True)
class PoseError:
    """The (θ, d) pair one representation measures: θ in radians, d in its length unit."""

    theta: float
    d: float


def dq_error(tcp_position, tcp_quat_xyzw, target_position, target_quat_xyzw) -> PoseError:
    """θ and d of Eq. 9 from the dual-quaternion difference of the TCP and target frames."""
    difference = dq.diff(dq.from_pose(tcp_position, tcp_quat_xyzw), dq.from_pose(target_position, target_quat_xyzw))
    return PoseError(float(dq.rotation_angle(difference)), float(dq.translation_distance(difference)))


def euler_error(tcp_position, tcp_quat_xyzw, target_position, target_quat_xyzw) -> PoseError:
    """The baseline's θ (raw XYZ Euler-angle L2 norm, rad) and d (Euclidean distance, m)."""
    return PoseError(
        float(euler_distance(tcp_quat_xyzw, target_quat_xyzw)), float(linear_distance(tcp_position, target_position))
    )


def euler_wrapped_error(tcp_position, tcp_quat_xyzw, target_position, target_quat_xyzw) -> PoseError:
    """The baseline without its seam: θ the XYZ Euler-angle difference wrapped per angle (rad), d as ``euler``'s."""
    return PoseError(float(wrapped_euler_distance(tcp_quat_xyzw, target_quat_xyzw)),
                     float(linear_distance(tcp_position, target_position)))


ERROR_MEASURES: dict[str, Callable[..., PoseError]] = {"dq": dq_error, "euler": euler_error,
                                                       "euler_wrapped": euler_wrapped_error}
assert tuple(ERROR_MEASURES) == REWARDS


def _lookup(table: dict, name: str, param: str):
    try:
        return table[name]
    except KeyError:
        raise ConfigError(f"unknown {param} {name!r}: use one of {', '.join(table)}") from None


def error_function(name: str) -> Callable[..., PoseError]:
    """The error measure of representation ``name``; an unknown name raises ConfigError listing the valid ones."""
    return _lookup(ERROR_MEASURES, name, "reward")


def weighted_error(error: PoseError, params: RewardParams) -> float:
    """E = λr·θ + λd·d (dimensionless): Eq. 9's denominator and the progress form's potential."""
    return params.lambda_r * error.theta + params.lambda_d * error.d


def magnitude(error: PoseError, params: RewardParams) -> float:
    """η·tanh(1 / (λr·θ + λd·d)), in (0, η]; equals η when θ = d = 0 (the limit, not a division by zero)."""
    denominator = weighted_error(error, params)
    if denominator <= 0.0:
        return params.eta
    return params.eta * float(np.tanh(1.0 / denominator))


def eq9(error: PoseError, previous: PoseError, params: RewardParams, *, rotation_controlled: bool = True,
        table_contact: bool = False) -> float:
    """Eq. 9: +magnitude when both θ and d shrank by more than the tolerance, −magnitude otherwise.

    ``rotation_controlled=False`` (the env's ``position`` action space, where the orientation
    is held fixed and θ cannot shrink) relaxes the θ condition to "did not grow by more than the
    tolerance"; with the paper's strict condition every step of that action space would be negative.
    """
    del table_contact  # not in the paper's Eq. 9
    tolerance = params.improvement_tolerance
    if rotation_controlled:
        theta_ok = error.theta < previous.theta - tolerance
    else:
        theta_ok = error.theta <= previous.theta + tolerance
    sign = 1.0 if theta_ok and error.d < previous.d - tolerance else -1.0
    return sign * magnitude(error, params)


def progress(error: PoseError, previous: PoseError, params: RewardParams, *, rotation_controlled: bool = True,
             table_contact: bool = False) -> float:
    """k·(E(t−1) − E(t)) − w·E(t) − c·table_contact: positive for a step that reduced the weighted error, 0
    for standing still (less w·E, ``error_cost``), ``contact_penalty`` less when the robot touched the table."""
    del rotation_controlled  # a held orientation simply contributes no change
    remaining = weighted_error(error, params)
    gain = params.progress_scale * (weighted_error(previous, params) - remaining)
    return gain - params.error_cost * remaining - params.contact_penalty * float(table_contact)


REWARD_FORM_FUNCTIONS: dict[str, Callable[..., float]] = {"eq9": eq9, "progress": progress}
assert tuple(REWARD_FORM_FUNCTIONS) == REWARD_FORMS


def reward_function(form: str) -> Callable[..., float]:
    """The reward form called ``form``; an unknown name raises ConfigError listing the valid ones."""
    return _lookup(REWARD_FORM_FUNCTIONS, form, "reward_form")


def reward(error: PoseError, previous: PoseError, params: RewardParams, *, form: str = "eq9",
           rotation_controlled: bool = True, table_contact: bool = False) -> float:
    """The reward of one step from this step's and the last step's errors, in form ``form``."""
    return reward_function(form)(error, previous, params, rotation_controlled=rotation_controlled,
                                 table_contact=table_contact)
