"""The UR5e in the world: joint control, the tool-centre-point (TCP) pose, and IK via ``kinematics``.

Frames: the **robot base frame** is the URDF root link ``base_link`` (REP-103: x forward, z up),
which the world places at ``scene.robot_base_xyz_m`` with the world's orientation. Every pose
here is in that frame unless a name says ``_world``. Positions in metres, quaternions in
PyBullet's (x, y, z, w) order, joint angles in radians in the order of
:data:`dqpipe.kinematics.UR5E_JOINT_NAMES`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pybullet
from scipy.spatial.transform import Rotation

from dqpipe import kinematics
from dqpipe.sim.world import World


def pose_matrix(position, quat_xyzw) -> np.ndarray:
    """4x4 homogeneous transform of a (position m, quaternion xyzw) pose."""
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    matrix[:3, 3] = position
    return matrix


def matrix_pose(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), quat_xyzw (4,) with w ≥ 0) of a 4x4 transform."""
    return matrix[:3, 3].copy(), Rotation.from_matrix(matrix[:3, :3]).as_quat(canonical=True)


UR5E_PEAK_TORQUE_NM = (300.0, 300.0, 300.0, 56.0, 56.0, 56.0)
"""Joint torque limits, N·m: about the UR5e's peak torques. With the nominal 150/28 N·m the wrists
saturate under the 2.3 kg gripper and a 5 cm step lags by centimetres."""


class Arm:
    """Joint-space control and Cartesian IK of the UR5e.

    Args:
        world: the World the robot is loaded in (its client and base frame).
        robot_id: body id of the combined robot.
        joint_indices: PyBullet joint indices of the six arm joints, in chain order.
        tcp_link: link index of the TCP frame.
        flange_to_tcp: 4x4 pose of the TCP in the URDF ``tool0`` (= DH frame 6) frame.
        max_torque_nm: per-joint motor torque limit for position control (N·m); default: about the
            UR5e's peak joint torques (size-3 joints for base, shoulder, elbow; size-1 for the wrists).
        position_gain: PyBullet's position gain for the joint motors.
    """

    def __init__(
        self,
        world: World,
        robot_id: int,
        joint_indices: Sequence[int],
        tcp_link: int,
        flange_to_tcp: np.ndarray,
        *,
        max_torque_nm: Sequence[float] = UR5E_PEAK_TORQUE_NM,
        position_gain: float = 0.2,
    ):
        self.world = world
        self.client_id = world.client_id
        self.robot_id = robot_id
        self.joint_indices = list(joint_indices)
        self.tcp_link = tcp_link
        self.dh6_from_tcp = kinematics.DH6_FROM_URDF_TOOL0 @ np.asarray(flange_to_tcp, dtype=np.float64)
        self.max_torque_nm = list(max_torque_nm)
        self.position_gain = position_gain

    def joint_positions(self) -> np.ndarray:
        states = pybullet.getJointStates(self.robot_id, self.joint_indices, physicsClientId=self.client_id)
        return np.array([s[0] for s in states])

    def reset_joints(self, q: Sequence[float]) -> None:
        """Teleport the joints to ``q`` (no dynamics) and hold them there."""
        for index, angle in zip(self.joint_indices, q):
            pybullet.resetJointState(self.robot_id, index, float(angle), 0.0, physicsClientId=self.client_id)
        self.command_joints(q)

    def command_joints(self, q: Sequence[float]) -> None:
        """Position-control references for the six joints; the motors track them as physics steps."""
        pybullet.setJointMotorControlArray(
            self.robot_id,
            self.joint_indices,
            pybullet.POSITION_CONTROL,
            targetPositions=[float(a) for a in q],
            forces=self.max_torque_nm,
            positionGains=[self.position_gain] * 6,
            physicsClientId=self.client_id,
        )

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The simulated TCP pose in the robot base frame: (position m, quat_xyzw)."""
        position, quat = self.world.pose_world_to_base(*self.world.link_pose(self.robot_id, self.tcp_link))
        return position, quat / np.linalg.norm(quat)  # PyBullet's are unit only to ~1e-8

    def forward(self, q: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose in the robot base frame for joint angles ``q``, by the DH model (no simulation)."""
        base_from_tcp = kinematics.URDF_BASE_LINK_FROM_DH_BASE @ kinematics.forward(q, tool=self.dh6_from_tcp)
        return matrix_pose(base_from_tcp)

    def inverse(self, position, quat_xyzw, q_current: Sequence[float], *,
                max_joint_step_rad: float | None = None) -> np.ndarray | None:
        """Joint angles putting the TCP at (position, quat_xyzw) in the base frame, nearest ``q_current``.

        Closed-form UR IK; None where the pose is out of reach, or where every solution moves a
        joint more than ``max_joint_step_rad`` from ``q_current``.
        """
        dh_base_from_tcp = kinematics.invert_transform(kinematics.URDF_BASE_LINK_FROM_DH_BASE) @ pose_matrix(
            position, quat_xyzw
        )
        return kinematics.inverse(dh_base_from_tcp, q_current, tool=self.dh6_from_tcp, max_joint_step=max_joint_step_rad)
