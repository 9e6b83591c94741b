"""The simulation's one physics rate, shared by the world, the gripper controller and the convert stage's
drop test (which runs before any world exists)."""

TIME_STEP_S = 1.0 / 240.0
"""PyBullet's time step, seconds (240 Hz, PyBullet's default): ``env.physics_substeps`` of them make a control step."""
