"""Image SAC on stable-baselines3's machinery: ``ImageSAC`` and :func:`make_agent`.

``ImageSAC`` subclasses SB3's ``SAC``: collection loop, callbacks, logger, ``save``/``load``,
``save_replay_buffer``/``load_replay_buffer`` and ``predict`` (deterministic = tanh of the Gaussian mean)
are SB3's. Replaced or added:

- ``train`` (one gradient update), following DrQ / SAC-AE: the shared encoder (``dqpipe.learn.policy``)
  encodes the images of ``obs`` (with gradients) and of ``next_obs`` (without) once per update, instead of
  SB3's five passes through two separate CNNs; the optional aux loss joins the critic loss.
- DrQ random shifts: with ``CompactDictReplayBuffer`` the buffer shifts the images while it gathers the
  batch; with other buffers ``train`` falls back to ``random_shift``.
- The warm-up behaviour (``warmup``): uniform random actions (SB3's), noisy oracle demonstrations, or the
  current policy (fine-tuning).
- ``overlap``: the gradient updates of one rollout run in a background thread while the next rollout is
  collected (PyBullet's C code and torch's kernels on different cores). That rollout acts with a snapshot
  of the policy from before those updates (one rollout of lag, sampled with its own seeded generator), and
  its transitions reach the replay buffer after the updates: deterministic, but not the same run as
  without overlap.
- ``load_training_state``: networks, optimizers *and* the entropy coefficient (SB3's ``set_parameters``
  leaves α at its initial value), and ``pending_updates`` so that a resumed run makes the same next update
  as an uninterrupted one.

Load a saved model with ``ImageSAC.load`` (not ``SAC.load``, whose ``train`` does not know this policy).
``benchmarks/bench_learner.py`` measures the update against SB3's default (figures in
``benchmarks/RESULTS.md``).
"""

from __future__ import annotations

import contextlib
import copy
import pickle
import random
import threading
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from scipy.spatial.transform import Rotation
from stable_baselines3 import SAC
from stable_baselines3.common.save_util import load_from_zip_file, recursive_setattr
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import VecEnv
from torch.nn import functional as F

from dqpipe.config import SacParams
from dqpipe.errors import AssetError, ConfigError
from dqpipe.learn.buffer import CompactDictReplayBuffer, check_buffer_fits
from dqpipe.learn.compute import resolve_device, resolve_precision
from dqpipe.learn.encoder import DEFAULT_KERNEL_SIZES, DEFAULT_STRIDES, smallest_image
from dqpipe.learn.policy import (
    IMAGES_KEY,
    SharedEncoderSACPolicy,
    bf16_supported,
    random_shift,
)
from dqpipe.sim.cameras import CAMERA_NAMES

if TYPE_CHECKING:
    from dqpipe.learn.snapshots import SnapshotSet

WARMUPS = ("random", "oracle", "policy")


class ImageSAC(SAC):
    """SB3 ``SAC`` whose ``train`` drives ``SharedEncoderSACPolicy`` (see the module docstring).

    Args:
        augment_pad: DrQ random-shift range in pixels (0: no augmentation). Handed to a
            ``CompactDictReplayBuffer`` at every ``train`` (also one from ``load_replay_buffer``).
        aux_weight: weight of the policy's aux-head loss (``aux_target``) beside the critic loss.
        warmup: the behaviour policy of the first ``learning_starts`` steps: ``"random"`` (SB3's
            uniform actions), ``"oracle"`` (the env's ``oracle_action`` plus Gaussian noise of std
            ``warmup_noise``: demonstrations in the replay buffer) or ``"policy"`` (the current actor,
            sampled: fine-tuning fills the buffer with its own behaviour before updating).
        warmup_yaw_offset_rad: with ``"oracle"``, each demonstration aims at its target turned about the base's
            vertical by its own offset, uniform in ±this (radians; 0: the true target). The oracle turns the
            gripper to the target's yaw, which the fixed cameras show: the offset keeps the gripper's yaw from
            giving the target's away to an encoder trained on these frames.
        overlap: collect the next rollout while this one's updates run (see the module docstring).
        critic_trains_encoder: the critic loss reaches the encoder (False: the critic reads detached features,
            and only the aux head's loss trains the encoder; ``sac.encoder: aux_only``).
        aux_snapshots: labelled posed-scene frames (:class:`~dqpipe.learn.snapshots.SnapshotSet`) the aux loss is
            computed on, a batch of them every update, instead of the replay batch (None). Not saved with the
            model: the training stage collects them again (``sac.aux_snapshots``).
        bf16_buffer_images: store the replay buffer's images as bf16 (True), uint8 (False), or where the
            encoder computes in bf16 on the CPU (None: :func:`bf16_buffer_images`); the updates are the same.

    Other arguments are SB3's ``SAC``'s; ``policy`` defaults to ``SharedEncoderSACPolicy``.
    """

    policy: SharedEncoderSACPolicy  # type: ignore[assignment]

    def __init__(
        self,
        policy: type[SharedEncoderSACPolicy] | str = SharedEncoderSACPolicy,
        env: GymEnv | str | None = None,
        *args: Any,
        augment_pad: int = 4,
        aux_weight: float = 1.0,
        warmup: str = "random",
        warmup_noise: float = 0.3,
        warmup_yaw_offset_rad: float = 0.0,
        overlap: bool = False,
        bf16_buffer_images: bool | None = None,
        critic_trains_encoder: bool = True,
        aux_snapshots: SnapshotSet | None = None,
        **kwargs: Any,
    ):
        if warmup not in WARMUPS:
            raise ValueError(f"warmup must be one of {', '.join(WARMUPS)}, got {warmup!r}")
        self.overlap = overlap
        self._background: _BackgroundUpdates | None = None
        self._behaviour_policy: SharedEncoderSACPolicy | None = None  # the overlapped rollout's snapshot
        self.behaviour_generator = th.Generator().manual_seed(int(kwargs.get("seed") or 0))
        self.aux_weight = aux_weight
        self.warmup, self.warmup_noise = warmup, warmup_noise
        self.warmup_yaw_offset_rad = warmup_yaw_offset_rad
        self._yaw_offset_episode, self._yaw_offset_rad = -1, 0.0  # the episode whose offset was drawn, and the offset
        self._warmup_rng = np.random.default_rng(kwargs.get("seed"))
        self.augment_pad = augment_pad
        self.bf16_buffer_images = bf16_buffer_images
        self.critic_trains_encoder = critic_trains_encoder
        self.aux_snapshots = aux_snapshots
        super().__init__(policy, env, *args, **kwargs)  # type: ignore[arg-type]

    def _sample_action(self, learning_starts: int, action_noise=None, n_envs: int = 1):
        if self._background is not None and self.num_timesteps >= learning_starts:
            actions = self._background.act(self._last_obs)
            return actions, actions
        if self.num_timesteps >= learning_starts or self.warmup == "random":
            return super()._sample_action(learning_starts, action_noise, n_envs)
        if self.warmup == "oracle":
            goal_quat = self._warmup_goal_quat()
            goal = {} if goal_quat is None else {"goal_quat_xyzw": goal_quat}
            actions = np.asarray(self.env.env_method("oracle_action", **goal), dtype=np.float64)
            actions = actions + self._warmup_rng.normal(0.0, self.warmup_noise, actions.shape)
        else:
            actions, _ = self.predict(self._last_obs, deterministic=False)
        actions = np.clip(actions, -1.0, 1.0).astype(np.float32)
        return actions, actions

    def _warmup_goal_quat(self) -> np.ndarray | None:
        """The demonstration's goal orientation (x, y, z, w; base frame): the target's, turned by this episode's
        yaw offset (None: the true target). The home target's: fixed for the episode, where a target chosen
        nearest the TCP (``env.symmetric_target: nearest``) would move away as the TCP turns towards it."""
        if not self.warmup_yaw_offset_rad:
            return None
        if self._episode_num != self._yaw_offset_episode:
            self._yaw_offset_episode = self._episode_num
            self._yaw_offset_rad = float(self._warmup_rng.uniform(-self.warmup_yaw_offset_rad, self.warmup_yaw_offset_rad))
        target = Rotation.from_quat(np.asarray(self.env.get_attr("home_target_quat_xyzw")[0], dtype=np.float64))
        return (Rotation.from_euler("z", self._yaw_offset_rad) * target).as_quat()

    pending_updates = 0
    """Gradient steps SB3's loop owed when the checkpoint this model resumed from was taken (it
    checkpoints inside a rollout, before that rollout's update): made before collecting anything new,
    so a resumed run makes the same next update as an uninterrupted one."""

    def apply_pending_updates(self) -> None:
        if self.pending_updates:
            steps, self.pending_updates = self.pending_updates, 0
            self.train(gradient_steps=steps, batch_size=self.batch_size)

    def finish_pending_updates(self) -> None:
        """The owed update of a run resumed from a checkpoint at its very last step, which calls no ``learn`` (and
        so no rollout, where :meth:`apply_pending_updates` runs): outside SB3's loop, whose logger it then needs."""
        if self.pending_updates:
            from stable_baselines3.common.logger import configure

            if getattr(self, "_logger", None) is None:
                self.set_logger(configure(None, [""]))  # the records of one update: nowhere, as nothing follows
            self.apply_pending_updates()
            self.synchronize()

    def collect_rollouts(self, env, callback, train_freq, replay_buffer, *args, **kwargs):
        self.apply_pending_updates()
        if self._background is None:
            return super().collect_rollouts(env, callback, train_freq, replay_buffer, *args, **kwargs)
        # Updates are running on the buffer: this rollout's transitions wait beside it until they finish.
        self._background.staged_for = replay_buffer
        try:
            return super().collect_rollouts(env, callback, train_freq, self._background, *args, **kwargs)
        finally:
            self.synchronize()

    def synchronize(self) -> None:
        """Wait for background updates (``overlap``), log them, and store the transitions collected
        meanwhile. Called before anything reads the model or the buffer: validation, checkpoints, the end."""
        background, self._background = self._background, None
        if background is not None:
            self._record_update_stats(background.finish())

    def learn(self, *args, **kwargs):
        try:
            return super().learn(*args, **kwargs)
        finally:
            self.synchronize()

    def rng_state(self) -> dict:
        """The model's own random streams, for a checkpoint: the behaviour policy's generator, the warm-up's
        (oracle noise, yaw offsets) and the action space's (SB3's random warm-up actions). ``save`` keeps none of
        them, and a model rebuilt with the same seed would start each stream again."""
        return {"behaviour": self.behaviour_generator.get_state(),
                "warmup": self._warmup_rng.bit_generator.state,
                "yaw_offset": (self._yaw_offset_episode, self._yaw_offset_rad),
                "action_space": self.action_space.np_random.bit_generator.state}

    def restore_rng_state(self, state: dict) -> None:
        """Continue the streams of :meth:`rng_state` (a checkpoint resumes only under the code that wrote it)."""
        self.behaviour_generator.set_state(state["behaviour"])
        self._warmup_rng.bit_generator.state = state["warmup"]
        self._yaw_offset_episode, self._yaw_offset_rad = state["yaw_offset"]
        self.action_space.np_random.bit_generator.state = state["action_space"]

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_background", "_behaviour_policy", "behaviour_generator",
                "aux_snapshots"]

    def load_training_state(self, path: str) -> None:
        """Load everything ``save`` wrote that shapes the next update: the networks, the optimizers and
        the entropy coefficient (SB3's ``set_parameters`` leaves ``log_ent_coef`` at its initial value)."""
        _, parameters, tensors = load_from_zip_file(path, device=self.device)
        self.set_parameters(parameters, exact_match=True, device=self.device)
        for name, value in (tensors or {}).items():
            recursive_setattr(self, f"{name}.data", value.data)

    def _encode_batch(
        self, obs_images: th.Tensor, next_images: th.Tensor, shift_pad: int = 0, obs_gradients: bool = True
    ) -> tuple[th.Tensor, th.Tensor]:
        """Features of obs (with gradients into the encoder unless ``obs_gradients`` is False) and of next_obs
        (no gradients), each image once.

        Args:
            shift_pad: random-shift the images here first (for buffers that do not augment while
                sampling; ``CompactDictReplayBuffer`` already returns shifted images).
        """
        batch = obs_images.shape[0]
        if shift_pad > 0:
            images = random_shift(th.cat([obs_images, next_images], dim=0), shift_pad)
            obs_images, next_images = images[:batch], images[batch:]
        with th.set_grad_enabled(obs_gradients):
            features = self.policy.encode(obs_images)
        with th.no_grad():
            next_features = self.policy.encode(next_images)
        return features, next_features

    def _buffer_shift_pad(self) -> int:
        """Hand the random shift to a ``CompactDictReplayBuffer`` (done while gathering the batch, ~free), and
        its image storage (bf16 where the encoder computes in bf16 on the CPU); return the shift ``train`` must
        still apply itself (other buffers). Called every ``train`` so a buffer from ``load_replay_buffer``
        follows this model's ``augment_pad`` and precision."""
        if isinstance(self.replay_buffer, CompactDictReplayBuffer):
            self.replay_buffer.augment_pad = self.augment_pad
            wanted = getattr(self, "bf16_buffer_images", None)  # models saved before the option: automatic
            self.replay_buffer.store_images_as_bf16(
                bf16_buffer_images(self.policy.bf16, self.device) if wanted is None else wanted)
            return 0
        return self.augment_pad

    def actor_loss(
        self, features: th.Tensor, obs: dict[str, th.Tensor], ent_coef: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """SAC actor loss on *detached* image features; returns (loss, log_prob)."""
        features = features.detach()  # the actor never trains the encoder
        actions_pi, log_prob = self.actor.action_log_prob(self.policy.actor_input(features, obs))
        q_pi = th.cat(self.critic(self.policy.critic_input(features, obs), actions_pi), dim=1)
        min_q_pi, _ = th.min(q_pi, dim=1, keepdim=True)
        return (ent_coef * log_prob.reshape(-1, 1) - min_q_pi).mean(), log_prob.reshape(-1, 1)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)
        if self.overlap:
            self.synchronize()  # one batch of updates at a time
            self._background = _BackgroundUpdates(self, gradient_steps, batch_size)
        else:
            self._record_update_stats(self._gradient_steps(gradient_steps, batch_size))

    def _gradient_steps(self, gradient_steps: int, batch_size: int) -> dict[str, list[float]]:
        """``gradient_steps`` SAC updates from the replay buffer; returns the losses (logged by the caller)."""
        self.policy.set_training_mode(True)
        shift_pad = self._buffer_shift_pad()
        ent_coef_losses, ent_coefs, actor_losses, critic_losses, aux_losses = [], [], [], [], []
        critic_trains_encoder = getattr(self, "critic_trains_encoder", True)
        snapshots = self.aux_snapshots if self.policy.aux_head is not None else None
        for gradient_step in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            discounts = data.discounts if data.discounts is not None else self.gamma
            obs, next_obs = data.observations, data.next_observations
            # With snapshots and aux_only no loss reaches the encoder through the replay batch: no graph for it.
            features, next_features = self._encode_batch(obs[IMAGES_KEY], next_obs[IMAGES_KEY], shift_pad,
                                                         obs_gradients=critic_trains_encoder or snapshots is None)

            # Entropy coefficient, from the current actor's log-probabilities (as SB3 does).
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                with th.no_grad():
                    _, log_prob = self.actor.action_log_prob(self.policy.actor_input(features.detach(), obs))
                ent_coef = th.exp(self.log_ent_coef.detach())
                ent_coef_loss = -(self.log_ent_coef * (log_prob.reshape(-1, 1) + self.target_entropy)).mean()
                ent_coef_losses.append(ent_coef_loss.item())
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()
            else:
                ent_coef = self.ent_coef_tensor
            ent_coefs.append(ent_coef.item())

            with th.no_grad():
                next_actions, next_log_prob = self.actor.action_log_prob(
                    self.policy.actor_input(next_features, next_obs)
                )
                next_q = th.cat(self.critic_target(self.policy.critic_input(next_features, next_obs), next_actions), 1)
                next_q, _ = th.min(next_q, dim=1, keepdim=True)
                next_q = next_q - ent_coef * next_log_prob.reshape(-1, 1)
                target_q = data.rewards + (1 - data.dones) * discounts * next_q

            # aux_only: the asymmetric critic has the true target; its loss would only pull the features around.
            critic_features = features if critic_trains_encoder else features.detach()
            current_q = self.critic(self.policy.critic_input(critic_features, obs), data.actions)
            critic_loss = 0.5 * sum(F.mse_loss(q, target_q) for q in current_q)
            assert isinstance(critic_loss, th.Tensor)
            critic_losses.append(critic_loss.item())
            encoder_loss = critic_loss
            if self.policy.aux_head is not None:
                if snapshots is None:
                    aux_features, aux_obs = features, obs
                else:
                    # Rendered and kept on the CPU; the replay buffer's batches come on the device, these must too.
                    aux_obs = {key: value.to(self.device) for key, value in snapshots.sample(batch_size, self.augment_pad).items()}
                    aux_features = self.policy.encode(aux_obs[IMAGES_KEY])
                aux_loss = self.policy.aux_loss(aux_features, aux_obs)
                aux_losses.append(aux_loss.item())
                encoder_loss = critic_loss + self.aux_weight * aux_loss
            self.critic.optimizer.zero_grad()
            encoder_loss.backward()  # trains the encoder, the Q heads (and the aux head)
            self.critic.optimizer.step()

            actor_loss, _ = self.actor_loss(features, obs, ent_coef)
            actor_losses.append(actor_loss.item())
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)

        self._n_updates += gradient_steps
        return {"ent_coef": ent_coefs, "actor_loss": actor_losses, "critic_loss": critic_losses,
                "ent_coef_loss": ent_coef_losses, "aux_loss": aux_losses}

    def _record_update_stats(self, stats: dict[str, list[float]]) -> None:
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for name, values in stats.items():
            if values:
                self.logger.record(f"train/{name}", np.mean(values))


class _BackgroundUpdates:
    """One batch of ``ImageSAC`` updates in a thread, the behaviour snapshot the overlapped rollout acts
    with, and that rollout's transitions (``add``, as a replay buffer), stored once the updates end."""

    def __init__(self, model: ImageSAC, gradient_steps: int, batch_size: int):
        self.model, self.staged_for, self.rows = model, None, []
        if model._behaviour_policy is None:
            model._behaviour_policy = copy.deepcopy(model.policy)  # once; refreshed below every time
        self.behaviour = model._behaviour_policy
        self.behaviour.load_state_dict(model.policy.state_dict())
        self.behaviour.set_training_mode(False)
        self.stats: dict[str, list[float]] = {}
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(gradient_steps, batch_size), daemon=True)
        self.thread.start()

    def _run(self, gradient_steps: int, batch_size: int) -> None:
        try:
            self.stats = self.model._gradient_steps(gradient_steps, batch_size)
        except BaseException as error:  # re-raised in the collecting thread by finish()
            self.error = error

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """Sampled actions of the snapshot policy (SAC's squashed Gaussian), noise from the model's
        ``behaviour_generator`` (the update thread draws from torch's global generator meanwhile)."""
        policy = self.behaviour
        obs, _ = policy.obs_to_tensor(observation)
        with th.no_grad():
            features = policy.encode(obs[IMAGES_KEY])
            mean, log_std = policy.actor._params(policy.actor_input(features, obs))
            noise = th.randn(mean.shape, generator=self.model.behaviour_generator).to(mean.device)
            actions = th.tanh(mean + log_std.exp() * noise)
        return np.clip(actions.cpu().numpy(), -1.0, 1.0).astype(np.float32)

    def add(self, *transition) -> None:
        self.rows.append(transition)

    def finish(self) -> dict[str, list[float]]:
        self.thread.join()
        if self.staged_for is not None:
            for transition in self.rows:
                self.staged_for.add(*transition)
        self.rows = []
        if self.error is not None:
            raise self.error
        return self.stats


def bf16_buffer_images(bf16_encoder: bool, device: th.device) -> bool:
    """Whether the replay buffer stores its images as bf16: where the encoder computes in bf16 on the CPU (a
    sampled batch then needs no conversion; on a GPU the conversion is cheap there and bf16 would double the
    bytes sent to it)."""
    return bool(bf16_encoder and bf16_supported(device) and th.device(device).type == "cpu")


def make_agent(
    env: GymEnv,
    sac: SacParams,
    seed: int,
    *,
    learning_starts: int | None = None,
    warmup: str | None = None,
    tensorboard_log: str | None = None,
    available_bytes: int | None = None,
    verbose: int = 0,
    augment_pad: int = 4,
    channels_last: bool = True,
    encoder_strides: Sequence[int] = DEFAULT_STRIDES,
    encoder_kernel_sizes: Sequence[int] = DEFAULT_KERNEL_SIZES,
    buffer_bf16_images: bool | None = None,
) -> ImageSAC:
    """An ``ImageSAC`` for a dqpipe env (one env; see :mod:`dqpipe.learn.policy` for the observation contract)
    with the settings of ``sac`` (:class:`~dqpipe.config.SacParams`, ``params.yaml``'s ``sac``).

    Checks that the encoder's filters split over the cameras and that the replay buffer fits in memory first
    (``ConfigError`` naming the fix, e.g. the largest ``sac.buffer_size`` that fits), before the env is stepped.

    Args:
        learning_starts, warmup: override ``sac``'s (fine-tuning warms up on its own policy).
        available_bytes: memory the buffer may use, for the guard (default: psutil's available).
        augment_pad: DrQ random-shift range in pixels when ``sac.augment``.
        channels_last, encoder_strides, encoder_kernel_sizes: the encoder's layout
            (``dqpipe.learn.encoder``); the defaults are the fastest measured that keep 16×16 positions at 84×84.
        buffer_bf16_images: ``ImageSAC``'s ``bf16_buffer_images`` (None: automatic; for benchmarks and tests).
    """
    n_envs = env.num_envs if isinstance(env, VecEnv) else 1
    if n_envs != 1:
        raise ValueError(f"make_agent supports one env, got a VecEnv with {n_envs}")
    cameras = len(CAMERA_NAMES)
    if sac.encoder_pool == "keypoints" and sac.encoder_channels % cameras:
        raise ConfigError(
            f"sac.encoder_channels={sac.encoder_channels} must be a multiple of the {cameras} cameras with "
            f"sac.encoder_pool=keypoints (each camera has its own filters): use {cameras * round(sac.encoder_channels / cameras)}"
        )
    resolution = env.observation_space["images"].shape[-1]
    needed = smallest_image(encoder_strides, encoder_kernel_sizes, sac.encoder_pool)
    if resolution < needed:
        raise ConfigError(
            f"scene.camera_resolution={resolution} is too small for the encoder's convolutions (kernels "
            f"{tuple(encoder_kernel_sizes)}, strides {tuple(encoder_strides)}, sac.encoder_pool={sac.encoder_pool}): "
            f"use at least {needed}"
        )
    torch_device = resolve_device(sac.device)
    use_bf16 = resolve_precision(sac.precision, torch_device) == "bf16"
    bf16_images = bf16_buffer_images(use_bf16, torch_device) if buffer_bf16_images is None else buffer_bf16_images
    check_buffer_fits(env.observation_space, env.action_space, sac.buffer_size, available_bytes=available_bytes,
                      bf16_images=bf16_images)
    pad = augment_pad if sac.augment else 0
    return ImageSAC(
        SharedEncoderSACPolicy,
        env,
        learning_rate=sac.learning_rate,
        buffer_size=sac.buffer_size,
        learning_starts=sac.learning_starts if learning_starts is None else learning_starts,
        batch_size=sac.batch_size,
        tau=sac.tau,
        gamma=sac.gamma,
        train_freq=sac.train_freq,
        gradient_steps=sac.gradient_steps,
        replay_buffer_class=CompactDictReplayBuffer,
        replay_buffer_kwargs={"seed": seed, "augment_pad": pad, "bf16_images": bf16_images},
        policy_kwargs={
            "features_dim": sac.features_dim,
            "asymmetric": sac.asymmetric,
            "bf16": use_bf16,
            "channels_last": channels_last,
            "encoder_channels": sac.encoder_channels,
            "encoder_pool": sac.encoder_pool,
            "encoder_image_groups": cameras,
            "encoder_strides": tuple(encoder_strides),
            "encoder_kernel_sizes": tuple(encoder_kernel_sizes),
            "actor_sees_target": sac.encoder == "state",
            "aux_target": sac.encoder in ("aux", "aux_only"),
            "aux_frame": sac.aux_frame,
        },
        augment_pad=pad,
        ent_coef=f"auto_{sac.initial_ent_coef}",
        aux_weight=sac.aux_weight,
        warmup=sac.warmup if warmup is None else warmup,
        warmup_noise=sac.warmup_noise,
        warmup_yaw_offset_rad=sac.warmup_yaw_offset_rad,
        overlap=sac.overlap,
        bf16_buffer_images=buffer_bf16_images,
        critic_trains_encoder=sac.encoder != "aux_only",
        tensorboard_log=tensorboard_log,
        verbose=verbose,
        seed=seed,
        device=torch_device,
    )


@contextlib.contextmanager
def global_random_state_kept():
    """Leave the process's global random generators (torch's, CUDA's where present, numpy's, Python's) as they were.

    Why: SB3's ``load`` seeds them all from the saved model's seed. A validation round that loads the agent in the
    training process (``workers: 1``) so restarted the training's exploration, entropy and posed-scene draws from one
    fixed state after every round, and a run came out differently with one worker than with two."""
    torch_state, numpy_state, python_state = th.get_rng_state(), np.random.get_state(), random.getstate()
    cuda_states = th.cuda.get_rng_state_all() if th.cuda.is_available() else None
    try:
        yield
    finally:
        th.set_rng_state(torch_state)
        np.random.set_state(numpy_state)
        random.setstate(python_state)
        if cuda_states is not None:
            th.cuda.set_rng_state_all(cuda_states)


def load_agent(path: str | Path, camera_resolution: int, device: str = "cpu") -> ImageSAC:
    """A saved ``ImageSAC`` (e.g. ``models/finetune/best_model.zip``), checked against the scene it will see: its
    images are ``camera_resolution`` pixels square (``params.scene.camera_resolution``), or a ``ConfigError`` naming
    the fix (a model's input size is fixed when it is trained). The caller checks that ``path`` exists, with its own
    hint for making one; a path that is not a saved agent (a folder, a truncated or foreign file) is an ``AssetError``."""
    if Path(path).is_dir():
        raise AssetError(f"model {path} is a folder: give the .zip inside it (e.g. {Path(path) / 'best_model.zip'})")
    try:
        with global_random_state_kept():
            model = ImageSAC.load(str(path), device=device)
    except (ValueError, KeyError, EOFError, RuntimeError, zipfile.BadZipFile, pickle.UnpicklingError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise AssetError(f"model {path} is not a saved agent ({reason}): re-run the stage that wrote it "
                         f"(`dvc repro finetune --force` for models/finetune/)") from None
    resolution_seen = model.observation_space["images"].shape[-1]
    if resolution_seen != camera_resolution:
        raise ConfigError(f"model {path} sees {resolution_seen} px images but scene.camera_resolution is "
                          f"{camera_resolution}: pass the --params it was trained with")
    return model
