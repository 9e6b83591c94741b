"""Closed-form UR5e IK (dqpipe.kinematics) against PyBullet's damped-least-squares IK.

Targets are ``forward(q_true)`` for ``q_true`` drawn uniformly within the joint limits, so every
target is reachable. Each solver starts from ``q_start = q_true + N(0, noise)`` (the arm is near
the answer, as in closed-loop control) and, for PyBullet, also from a fixed home pose. Errors are
measured with ``kinematics.forward`` on the returned joints (float64; PyBullet's own FK agrees
with it to ~4e-8 m and ~4e-7 rad, see tests/test_kinematics.py), position in metres and rotation angle in radians.

Prints one JSON object. Run: ``.venv/bin/python benchmarks/bench_ik.py [--n 1000] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import time

import airo_models
import numpy as np
import pybullet as p

from dqpipe.cli import exit_status
from dqpipe import kinematics as kin

HOME = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])


@contextlib.contextmanager
def _stdout_to_stderr():
    """Send fd 1 to stderr meanwhile: PyBullet's C code prints URDF warnings on stdout,
    which must carry only the JSON."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _median_us(durations_ns: list[int]) -> float:
    return statistics.median(durations_ns) / 1e3


def _error_summary(q_solutions: np.ndarray, targets: np.ndarray) -> dict[str, float]:
    position_error, rotation_error = kin.pose_error(kin.forward(q_solutions), targets)
    return {
        "max_position_error_m": float(position_error.max()),
        "median_position_error_m": float(np.median(position_error)),
        "max_rotation_error_rad": float(rotation_error.max()),
        "median_rotation_error_rad": float(np.median(rotation_error)),
        "fraction_within_1mm_1mrad": float(np.mean((position_error < 1e-3) & (rotation_error < 1e-3))),
    }


def bench_closed_form(targets: np.ndarray, q_start: np.ndarray, q_true: np.ndarray) -> dict[str, float]:
    solutions, durations = [], []
    for target, start in zip(targets, q_start):
        t0 = time.perf_counter_ns()
        solution = kin.inverse(target, start)
        durations.append(time.perf_counter_ns() - t0)
        solutions.append(np.full(6, np.nan) if solution is None else solution)
    solutions = np.array(solutions)
    found = np.all(np.isfinite(solutions), axis=1)
    result = {"median_us_per_call": _median_us(durations), "fraction_solved": float(found.mean())}
    result.update(_error_summary(solutions[found], targets[found]))
    # The nearest branch to a start 'noise' away from q_true should be q_true itself.
    result["fraction_returned_q_true"] = float(np.mean(np.all(np.abs(solutions - q_true) < 1e-6, axis=1)))
    return result


def bench_pybullet(
    targets: np.ndarray, q_start: np.ndarray, max_iterations: int, residual_threshold: float
) -> dict[str, float]:
    client = p.connect(p.DIRECT)
    try:
        with _stdout_to_stderr():
            body = p.loadURDF(airo_models.get_urdf_path("ur5e"), useFixedBase=True, physicsClientId=client)
        joint_of, link_of = {}, {}
        for index in range(p.getNumJoints(body, physicsClientId=client)):
            info = p.getJointInfo(body, index, physicsClientId=client)
            joint_of[info[1].decode()] = index
            link_of[info[12].decode()] = index
        joints = [joint_of[name] for name in kin.UR5E_JOINT_NAMES]
        # PyBullet works in the URDF base_link frame (the world here) on the tool0 link (= DH frame 6).
        targets_urdf = kin.URDF_BASE_LINK_FROM_DH_BASE @ targets @ kin.DH6_FROM_URDF_TOOL0
        solutions, durations = [], []
        for target, start in zip(targets_urdf, q_start):
            for joint, angle in zip(joints, start):
                p.resetJointState(body, joint, angle, physicsClientId=client)
            quaternion_xyzw = _matrix_to_quaternion_xyzw(target[:3, :3])
            t0 = time.perf_counter_ns()
            solution = p.calculateInverseKinematics(
                body,
                link_of["tool0"],
                target[:3, 3].tolist(),
                quaternion_xyzw,
                maxNumIterations=max_iterations,
                residualThreshold=residual_threshold,
                physicsClientId=client,
            )
            durations.append(time.perf_counter_ns() - t0)
            solutions.append(solution)
    finally:
        p.disconnect(client)
    result = {
        "median_us_per_call": _median_us(durations),
        "max_iterations": max_iterations,
        "residual_threshold": residual_threshold,
    }
    result.update(_error_summary(np.array(solutions), targets))
    return result


def _matrix_to_quaternion_xyzw(rotation: np.ndarray) -> list[float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method, stable for any angle)."""
    trace = np.trace(rotation)
    candidates = [trace, rotation[0, 0], rotation[1, 1], rotation[2, 2]]
    largest = int(np.argmax(candidates))
    if largest == 0:
        w = 0.5 * np.sqrt(1.0 + trace)
        x = (rotation[2, 1] - rotation[1, 2]) / (4.0 * w)
        y = (rotation[0, 2] - rotation[2, 0]) / (4.0 * w)
        z = (rotation[1, 0] - rotation[0, 1]) / (4.0 * w)
    else:
        i = largest - 1
        j, k = (i + 1) % 3, (i + 2) % 3
        v = np.zeros(3)
        v[i] = 0.5 * np.sqrt(1.0 + rotation[i, i] - rotation[j, j] - rotation[k, k])
        v[j] = (rotation[j, i] + rotation[i, j]) / (4.0 * v[i])
        v[k] = (rotation[k, i] + rotation[i, k]) / (4.0 * v[i])
        w = (rotation[k, j] - rotation[j, k]) / (4.0 * v[i])
        x, y, z = v
    return [float(x), float(y), float(z), float(w)]


def bench_forward(q: np.ndarray) -> dict[str, float]:
    durations = []
    for config in q:
        t0 = time.perf_counter_ns()
        kin.forward(config)
        durations.append(time.perf_counter_ns() - t0)
    t0 = time.perf_counter_ns()
    kin.forward(q)
    batch_ns = time.perf_counter_ns() - t0
    return {"median_us_per_call": _median_us(durations), "batched_us_per_config": batch_ns / 1e3 / len(q)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000, help="number of random reachable targets")
    parser.add_argument("--seed", type=int, default=0, help="seed of the numpy Generator")
    parser.add_argument("--noise", type=float, default=0.05, help="start = q_true + N(0, noise) rad")
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    lower, upper = np.array(kin.UR5E_JOINT_LIMITS.lower), np.array(kin.UR5E_JOINT_LIMITS.upper)
    q_true = rng.uniform(lower, upper, size=(args.n, 6))
    q_start = q_true + rng.normal(scale=args.noise, size=q_true.shape)
    targets = kin.forward(q_true)
    home = np.broadcast_to(HOME, q_true.shape)

    report = {
        "n_targets": args.n,
        "seed": args.seed,
        "start_noise_rad": args.noise,
        "forward": bench_forward(q_true),
        "closed_form_ik": bench_closed_form(targets, q_start, q_true),
        "pybullet_dls_ik_near_start_default": bench_pybullet(targets, q_start, 20, 1e-4),
        "pybullet_dls_ik_near_start_200_iterations": bench_pybullet(targets, q_start, 200, 1e-10),
        "pybullet_dls_ik_home_start_default": bench_pybullet(targets, home, 20, 1e-4),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
