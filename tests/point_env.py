"""A test double for dqpipe's observation *space* only (``images`` uint8, 7-D ``tcp``, privileged 7-D ``target``):
a point that moves by the action towards a target, reward = -distance. Shared by the learner and compute tests (a
module beside them, importable however pytest is started, unlike ``tests.test_learner``)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

IMG = (6, 24, 24)


class PointReachEnv(gym.Env):
    """A point in a 1 m cube moves by ``step_m · action`` towards a random target (positions in metres,
    quaternions (x, y, z, w), identity). Images are random uint8 noise brightened near the target."""

    metadata: dict = {"render_modes": []}

    def __init__(self, max_steps: int = 20, step_m: float = 0.1, success_m: float = 0.1, with_target: bool = True,
                 image_shape: tuple[int, int, int] = IMG):
        self.image_shape = image_shape
        keys = {
            "images": spaces.Box(0, 255, image_shape, np.uint8),
            "tcp": spaces.Box(-np.inf, np.inf, (7,), np.float32),
        }
        if with_target:
            keys["target"] = spaces.Box(-np.inf, np.inf, (7,), np.float32)
        self.observation_space = spaces.Dict(keys)
        self.action_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.max_steps, self.step_m, self.success_m = max_steps, step_m, success_m
        self.n_env_steps = 0
        self._rng = np.random.default_rng(0)

    def oracle_action(self) -> np.ndarray:
        """The straight step towards the target (the scripted reference the warm-up may follow)."""
        return np.clip((self._target - self._point) / self.step_m, -1.0, 1.0).astype(np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        quat_xyzw = np.array([0, 0, 0, 1], np.float32)
        images = self._rng.integers(0, 128, self.image_shape, dtype=np.uint8)
        images[:, : int((self.image_shape[1] - 1) * self._target[0]) + 1, :] += 100
        obs = {
            "images": images,
            "tcp": np.concatenate([self._point, quat_xyzw]).astype(np.float32),
        }
        if "target" in self.observation_space.spaces:
            obs["target"] = np.concatenate([self._target, quat_xyzw]).astype(np.float32)
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._point = self._rng.uniform(0, 1, 3)
        self._target = self._rng.uniform(0, 1, 3)
        self._t = 0
        return self._obs(), {}

    def step(self, action):
        self.n_env_steps += 1
        self._t += 1
        self._point = np.clip(self._point + self.step_m * np.asarray(action, float), 0, 1)
        dist = float(np.linalg.norm(self._point - self._target))
        terminated = dist < self.success_m
        truncated = self._t >= self.max_steps and not terminated
        return self._obs(), -dist, terminated, truncated, {}
