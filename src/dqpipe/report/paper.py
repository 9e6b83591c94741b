"""The paper's reported figures, as the reports quote them beside ours."""

from __future__ import annotations




# Source: Frau-Alfaro et al., "Robotic approach trajectory using Reinforcement Learning with Dual Quaternions",
# Table III (final error between the end effector and the object pose, mean of 50 evaluation episodes).
# Their "Linear reward agent" row is the Euler baseline.
PAPER_TABLE_III = {
    "dq": {"linear_error_m": 0.11, "angle_error_rad": 0.80},
    "euler": {"linear_error_m": 0.71, "angle_error_rad": 1.45},
}
# Source: the authors' plotting script for Fig. 4 (repository DanielFrauAlfaro/ur5-rl), as summarised in
# shared/paper/README.md: grasp success about 0.7 ± 0.2 for DQ against 0.15 ± 0.1 for Euler.
PAPER_GRASP_SUCCESS = {"dq": (0.7, 0.2), "euler": (0.15, 0.1)}
PAPER_GRASP_SOURCE = "the authors' plotting script for Fig. 4 (DanielFrauAlfaro/ur5-rl), not the paper's text"
