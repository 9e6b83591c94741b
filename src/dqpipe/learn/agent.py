"""SAC from images on stable-baselines3's machinery, with one image encoder shared by actor and critics.

``ImageSAC`` subclasses SB3's ``SAC``: collection loop, callbacks, logger, ``save``/``load``,
``save_replay_buffer``/``load_replay_buffer`` and ``predict`` (deterministic = tanh of the Gaussian mean)
are SB3's. Only ``train`` (one gradient update) is replaced, following DrQ / SAC-AE:

- One ``ImageEncoder`` (``dqpipe.learn.encoder``) encodes the images of ``obs`` and of ``next_obs`` once
  per update, instead of SB3's five passes through two separate CNNs.
- The critic loss trains the encoder (the critic optimizer holds the encoder's parameters); the actor
  gets detached features, so its loss never reaches the encoder.
- Target critics: the Polyak-averaged copies hold the Q heads only, and the next-state features come
  from the online encoder under ``no_grad`` (DrQ-v2's choice; ``target_encoder="online"``). A
  Polyak-averaged encoder copy (SAC-AE's choice, ``target_encoder="polyak"``) costs one more encoder
  pass per update.
- ``encoder_pass="split"`` runs ``obs`` with gradients and ``next_obs`` without, ``"joint"`` runs the
  concatenated 2B batch in one forward (the backward then also spans the next-state half).
- Optional bf16 autocast (CPU needs oneDNN bf16, e.g. AMX; CUDA needs bf16 support) for the conv stack
  and its linear layer; master weights, LayerNorm, the MLP heads and all losses stay fp32.
- Optional DrQ random-shift augmentation: each image of the batch (obs and next_obs independently) is
  shifted by up to ``augment_pad`` pixels with edge replication. With ``CompactDictReplayBuffer`` the
  buffer does it while gathering the batch (crops straight from the unpadded ring, ~free); with other
  buffers ``train`` falls back to ``random_shift`` on the sampled tensors.
- Asymmetric critic: when the observation has a privileged ``"target"`` key (the true target pose),
  only the critic sees it; the actor's inputs are the image features and the other vector keys.

Measured on this shared 2-core AMX CPU (benchmarks/bench_learner.py: 6×84×84 uint8 + 9-D tcp, + 9-D
target for our critic; batch 256; interleaved rounds, median ms per update, load average ~2.5):

- SB3 default ``MultiInputPolicy``: 476 (2 threads), 900 (1 thread)
- ours, defaults (bf16, 8×8 s4 encoder, buffer-side shift): 68 (7.0× SB3), 112 (8.0×)
- ours without augmentation: 67, 106
- ours fp32: 140, 240
- ours with the previous 3×3 (s2, s2, s1, s1) encoder: 115, 207

Where the time went: the random shift moved into the buffer's batch gather (was ~30 ms as a separate
pass, now within noise); the buffer stores images channels-last, so the uint8 → bf16 conversion is a
plain elementwise copy (~2 ms per 256 images instead of ~17 ms with a layout change); the 8×8 stride-4
first layer shrinks the largest activation map 4× (its ReLU, ReLU-backward and conv backward were the
biggest items). Earlier measurements with the 3×3 encoder: bf16 joint pass 206 ms vs split 148;
Polyak target encoder same cost as online within noise (in the split pass both are one no-grad pass).
Defaults: bf16 where supported, channels_last, split pass, augmentation on (DrQ's sample-efficiency
gain, now free), asymmetric critic on, online target encoder.

Load a saved model with ``ImageSAC.load`` (not ``SAC.load``, whose ``train`` does not know this policy).

Observation contract: ``spaces.Dict`` with ``"images"`` uint8 (C, H, W) and float vector keys
(``"tcp"``: tool position in metres and quaternion (x, y, z, w), robot base frame; optional
``"target"``). Actions: ``spaces.Box`` in [-1, 1].
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file, recursive_setattr
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import get_device, polyak_update
from stable_baselines3.common.vec_env import VecEnv
from torch import nn
from torch.nn import functional as F

from dqpipe.learn.buffer import CompactDictReplayBuffer, check_buffer_fits
from dqpipe.learn.encoder import DEFAULT_KERNEL_SIZES, DEFAULT_STRIDES, ImageEncoder

IMAGES_KEY = "images"
PRIVILEGED_KEYS = ("target",)
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SB3's SAC bounds
ERROR_POSITION_SCALE = 10.0  # target-minus-TCP position in decimetres: it then spreads like the rotation columns' differences
WARMUPS = ("random", "oracle", "policy")


@functools.lru_cache(maxsize=None)
def _bf16_supported_on(device_type: str) -> bool:
    if device_type == "cuda":
        return th.cuda.is_available() and th.cuda.is_bf16_supported()
    if device_type == "cpu":
        return bool(th.backends.mkldnn.is_available() and th.ops.mkldnn._is_mkldnn_bf16_supported())
    return False


def bf16_supported(device: th.device | str) -> bool:
    """Whether bf16 autocast runs natively on ``device`` (oneDNN bf16 on CPU, bf16 CUDA)."""
    return _bf16_supported_on(th.device(device).type)


def random_shift(images: th.Tensor, pad: int) -> th.Tensor:
    """DrQ augmentation: shift each image of (N, C, H, W) by its own random (dy, dx) in [-pad, pad] pixels,
    replicating the edges (= pad by ``pad`` with edge values, crop back to H×W at a random offset).
    Offsets come from torch's RNG.

    On CPU the crops are numpy slice copies (torch's uint8 ``index_select`` on the H/W axes measured
    ~10× slower here); on other devices one gather from an unfolded view.
    """
    if pad <= 0:
        return images
    n, _, h, w = images.shape
    offsets = th.randint(0, 2 * pad + 1, (2, n), device=images.device)
    if images.device.type == "cpu":
        padded = np.pad(images.numpy(), ((0, 0), (0, 0), (pad, pad), (pad, pad)), mode="edge")
        out = np.empty(images.shape, dtype=padded.dtype)
        for i, (dy, dx) in enumerate(offsets.T.tolist()):
            out[i] = padded[i, :, dy : dy + h, dx : dx + w]
        return th.from_numpy(out)
    rows = th.arange(-pad, h + pad, device=images.device).clamp_(0, h - 1)
    cols = th.arange(-pad, w + pad, device=images.device).clamp_(0, w - 1)
    windows = images.index_select(2, rows).index_select(3, cols).unfold(2, h, 1).unfold(3, w, 1)
    return windows[th.arange(n, device=images.device), :, offsets[0], offsets[1]]


class SquashedGaussianActor(nn.Module):
    """features → tanh-squashed Gaussian over actions in [-1, 1] (SB3's SAC actor head, no encoder)."""

    def __init__(self, input_dim: int, action_dim: int, net_arch: Sequence[int]):
        super().__init__()
        self.latent_pi = nn.Sequential(*create_mlp(input_dim, -1, list(net_arch), nn.ReLU))
        last = net_arch[-1] if len(net_arch) > 0 else input_dim
        self.mu = nn.Linear(last, action_dim)
        self.log_std = nn.Linear(last, action_dim)
        self.action_dist = SquashedDiagGaussianDistribution(action_dim)

    def _params(self, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        latent = self.latent_pi(x)
        return self.mu(latent), th.clamp(self.log_std(latent), LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, x: th.Tensor, deterministic: bool = False) -> th.Tensor:
        mean, log_std = self._params(x)
        return self.action_dist.actions_from_params(mean, log_std, deterministic=deterministic)

    def action_log_prob(self, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, log_std = self._params(x)
        return self.action_dist.log_prob_from_params(mean, log_std)


class TwinQ(nn.Module):
    """``n_critics`` Q-value MLPs on (features, action)."""

    def __init__(self, input_dim: int, action_dim: int, net_arch: Sequence[int], n_critics: int = 2):
        super().__init__()
        self.q_networks = nn.ModuleList(
            nn.Sequential(*create_mlp(input_dim + action_dim, 1, list(net_arch), nn.ReLU)) for _ in range(n_critics)
        )

    def forward(self, x: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        xa = th.cat([x, actions], dim=1)
        return tuple(q(xa) for q in self.q_networks)


class SharedEncoderSACPolicy(BasePolicy):
    """SAC policy whose actor and critics share one ``ImageEncoder``.

    Attributes SB3's ``SAC`` relies on: ``actor`` (with ``.optimizer``: actor head only), ``critic``
    (with ``.optimizer``: encoder + Q heads), ``critic_target`` (Q heads, Polyak-averaged).

    :param features_dim: image feature length.
    :param net_arch: hidden layers of the actor and of each Q MLP.
    :param encoder_channels, encoder_strides, encoder_kernel_sizes: see ``ImageEncoder``.
    :param asymmetric: let the critic see the privileged keys (``"target"``) when present.
    :param bf16: bf16 autocast for the encoder's conv stack and linear layer (fp32 master weights).
    :param channels_last: NHWC activations in the encoder.
    :param target_encoder: ``"online"`` (no_grad online encoder for next-state features) or ``"polyak"``
        (a Polyak-averaged encoder copy, ``encoder_tau``).
    :param actor_sees_target: the actor also reads the privileged target, relative to the TCP (the
        state-based check).
    :param aux_target: an auxiliary linear head on the image features that regresses the privileged
        target relative to the TCP (``target_error``); its loss trains the encoder beside the critic's, so the features must
        locate the object (Pinto et al. 2017's state-predicting bottleneck), and the actor reads its
        estimate. Only the loss reads the true target: at test time the estimate comes from the images.
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_dim: int = 50,
        net_arch: Sequence[int] = (256, 256),
        encoder_channels: int = 32,
        encoder_strides: Sequence[int] = DEFAULT_STRIDES,
        asymmetric: bool = True,
        bf16: bool = False,
        channels_last: bool = True,
        target_encoder: Literal["online", "polyak"] = "online",
        n_critics: int = 2,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        use_sde: bool = False,
        encoder_kernel_sizes: Sequence[int] = DEFAULT_KERNEL_SIZES,
        actor_sees_target: bool = False,
        aux_target: bool = False,
    ):
        if use_sde:
            raise ValueError("SharedEncoderSACPolicy does not support gSDE (use_sde=True)")
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=False,  # the encoder divides by 255 itself
        )
        if not isinstance(observation_space, spaces.Dict) or IMAGES_KEY not in observation_space.spaces:
            raise TypeError(f"SharedEncoderSACPolicy needs a spaces.Dict observation with an {IMAGES_KEY!r} key")
        if target_encoder not in ("online", "polyak"):
            raise ValueError(f"target_encoder must be 'online' or 'polyak', got {target_encoder!r}")
        self.features_dim = features_dim
        self.net_arch = tuple(net_arch)
        self.encoder_channels = encoder_channels
        self.encoder_strides = tuple(encoder_strides)
        self.encoder_kernel_sizes = tuple(encoder_kernel_sizes)
        self.asymmetric = asymmetric
        self.bf16 = bf16
        self.channels_last = channels_last
        self.target_encoder = target_encoder
        self.n_critics = n_critics

        vector_keys = sorted(k for k in observation_space.spaces if k != IMAGES_KEY)
        privileged = [k for k in vector_keys if k in PRIVILEGED_KEYS]
        if (actor_sees_target or aux_target) and not privileged:
            raise ValueError("actor_sees_target and aux_target need the privileged 'target' key in the observation")
        if privileged and observation_space.spaces.get("tcp", None) is not None:
            if observation_space.spaces["tcp"].shape != observation_space.spaces["target"].shape:
                raise ValueError("the 'tcp' and 'target' keys must have the same shape (the policy uses their difference)")
        self.actor_sees_target, self.aux_target = actor_sees_target, aux_target
        self.actor_keys = [k for k in vector_keys if k not in PRIVILEGED_KEYS]
        self.critic_keys = self.actor_keys + (privileged if asymmetric else [])

        def width(keys: list[str]) -> int:
            return features_dim + sum(int(np.prod(observation_space.spaces[k].shape)) for k in keys)

        action_dim = int(np.prod(action_space.shape))
        self.encoder = ImageEncoder(
            observation_space.spaces[IMAGES_KEY].shape,
            features_dim=features_dim,
            channels=encoder_channels,
            strides=self.encoder_strides,
            channels_last=channels_last,
            kernel_sizes=self.encoder_kernel_sizes,
        )
        # The target relative to the TCP (target_error): what a reach acts on. An MLP given both absolute poses
        # must learn their difference at centimetre scale itself, and learns the reach far more slowly.
        error_dim = int(np.prod(observation_space.spaces["target"].shape)) if privileged else 0
        self.error_dim = error_dim
        actor_extra = error_dim if (actor_sees_target or aux_target) else 0
        critic_extra = error_dim if (asymmetric and privileged) else 0
        self.actor = SquashedGaussianActor(width(self.actor_keys) + actor_extra, action_dim, self.net_arch)
        self.critic = TwinQ(width(self.critic_keys) + critic_extra, action_dim, self.net_arch, n_critics)
        self.critic_target = TwinQ(width(self.critic_keys) + critic_extra, action_dim, self.net_arch, n_critics)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.encoder_target: ImageEncoder | None = None
        if target_encoder == "polyak":
            self.encoder_target = ImageEncoder(
                observation_space.spaces[IMAGES_KEY].shape, features_dim, encoder_channels, self.encoder_strides,
                channels_last, self.encoder_kernel_sizes,
            )
            self.encoder_target.load_state_dict(self.encoder.state_dict())
            self.encoder_target.requires_grad_(False)

        self.aux_head: nn.Linear | None = None
        if aux_target:
            self.aux_head = nn.Linear(features_dim, error_dim)

        lr = lr_schedule(1)
        self.actor.optimizer = self.optimizer_class(self.actor.parameters(), lr=lr, **self.optimizer_kwargs)
        aux_parameters = [*self.aux_head.parameters()] if self.aux_head is not None else []
        self.critic.optimizer = self.optimizer_class(
            [*self.encoder.parameters(), *self.critic.parameters(), *aux_parameters], lr=lr, **self.optimizer_kwargs
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.pop("normalize_images", None)
        data.update(
            features_dim=self.features_dim,
            net_arch=self.net_arch,
            encoder_channels=self.encoder_channels,
            encoder_strides=self.encoder_strides,
            encoder_kernel_sizes=self.encoder_kernel_sizes,
            asymmetric=self.asymmetric,
            bf16=self.bf16,
            channels_last=self.channels_last,
            target_encoder=self.target_encoder,
            n_critics=self.n_critics,
            actor_sees_target=self.actor_sees_target,
            aux_target=self.aux_target,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            lr_schedule=self._dummy_schedule,  # type: ignore[attr-defined]
        )
        return data

    @staticmethod
    def _dummy_schedule(_: float) -> float:
        return 0.0

    # -- pieces the training step composes ---------------------------------------------------------

    def encode(self, images: th.Tensor, target: bool = False) -> th.Tensor:
        """uint8 (N, C, H, W) images → fp32 (N, features_dim) features (target=True: Polyak encoder)."""
        encoder = self.encoder_target if (target and self.encoder_target is not None) else self.encoder
        return encoder(images, bf16=self.bf16 and bf16_supported(images.device.type))

    @staticmethod
    def target_error(obs: dict[str, th.Tensor]) -> th.Tensor:
        """``target − tcp`` feature-wise, the position part in decimetres (ERROR_POSITION_SCALE)."""
        error = obs["target"].float().flatten(1) - obs["tcp"].float().flatten(1)
        return th.cat([error[:, :3] * ERROR_POSITION_SCALE, error[:, 3:]], dim=1)

    def actor_input(self, features: th.Tensor, obs: dict[str, th.Tensor]) -> th.Tensor:
        inputs = [features, *(obs[k].float().flatten(1) for k in self.actor_keys)]
        if self.actor_sees_target:
            inputs.append(self.target_error(obs))
        elif self.aux_head is not None:
            inputs.append(self.aux_head(features).detach())  # its estimate, from the images alone
        return th.cat(inputs, dim=1)

    def critic_input(self, features: th.Tensor, obs: dict[str, th.Tensor]) -> th.Tensor:
        inputs = [features, *(obs[k].float().flatten(1) for k in self.critic_keys)]
        if "target" in self.critic_keys:
            inputs.append(self.target_error(obs))
        return th.cat(inputs, dim=1)

    def aux_loss(self, features: th.Tensor, obs: dict[str, th.Tensor]) -> th.Tensor:
        """MSE of the aux head's estimate of :meth:`target_error` from the image features."""
        return F.mse_loss(self.aux_head(features), self.target_error(obs))

    def forward(self, obs: dict[str, th.Tensor], deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: dict[str, th.Tensor], deterministic: bool = False) -> th.Tensor:  # type: ignore[override]
        features = self.encode(observation[IMAGES_KEY])
        return self.actor(self.actor_input(features, observation), deterministic=deterministic)

    def set_training_mode(self, mode: bool) -> None:
        self.train(mode)
        self.critic_target.train(False)


class ImageSAC(SAC):
    """SB3 ``SAC`` whose ``train`` drives ``SharedEncoderSACPolicy`` (see the module docstring).

    :param augment_pad: DrQ random-shift range in pixels (0: no augmentation). Handed to a
        ``CompactDictReplayBuffer`` at every ``train`` (also one from ``load_replay_buffer``).
    :param encoder_pass: ``"split"`` or ``"joint"`` (see the module docstring).
    :param encoder_tau: Polyak coefficient of the encoder copy when the policy's
        ``target_encoder="polyak"``.
    :param aux_weight: weight of the policy's aux-head loss (``aux_target``) beside the critic loss.
    :param warmup: the behaviour policy of the first ``learning_starts`` steps: ``"random"`` (SB3's
        uniform actions), ``"oracle"`` (the env's ``oracle_action`` plus Gaussian noise of std
        ``warmup_noise``: demonstrations in the replay buffer) or ``"policy"`` (the current actor,
        sampled: fine-tuning fills the buffer with its own behaviour before updating).
    Other arguments are SB3's ``SAC``'s; ``policy`` defaults to ``SharedEncoderSACPolicy``.
    """

    policy: SharedEncoderSACPolicy  # type: ignore[assignment]

    def __init__(
        self,
        policy: type[SharedEncoderSACPolicy] | str = SharedEncoderSACPolicy,
        env: GymEnv | str | None = None,
        *args: Any,
        augment_pad: int = 4,
        encoder_pass: Literal["split", "joint"] = "split",
        encoder_tau: float = 0.05,
        aux_weight: float = 1.0,
        warmup: str = "random",
        warmup_noise: float = 0.3,
        **kwargs: Any,
    ):
        if encoder_pass not in ("split", "joint"):
            raise ValueError(f"encoder_pass must be 'split' or 'joint', got {encoder_pass!r}")
        if warmup not in WARMUPS:
            raise ValueError(f"warmup must be one of {', '.join(WARMUPS)}, got {warmup!r}")
        self.aux_weight = aux_weight
        self.warmup, self.warmup_noise = warmup, warmup_noise
        self._warmup_rng = np.random.default_rng(kwargs.get("seed"))
        self.augment_pad = augment_pad
        self.encoder_pass = encoder_pass
        self.encoder_tau = encoder_tau
        super().__init__(policy, env, *args, **kwargs)  # type: ignore[arg-type]

    def _sample_action(self, learning_starts: int, action_noise=None, n_envs: int = 1):
        if self.num_timesteps >= learning_starts or self.warmup == "random":
            return super()._sample_action(learning_starts, action_noise, n_envs)
        if self.warmup == "oracle":
            actions = np.asarray(self.env.env_method("oracle_action"), dtype=np.float64)
            actions = actions + self._warmup_rng.normal(0.0, self.warmup_noise, actions.shape)
        else:
            actions, _ = self.predict(self._last_obs, deterministic=False)
        actions = np.clip(actions, -1.0, 1.0).astype(np.float32)
        return actions, actions

    pending_updates = 0
    """Gradient steps SB3's loop owed when the checkpoint this model resumed from was taken (it
    checkpoints inside a rollout, before that rollout's update): made before collecting anything new,
    so a resumed run makes the same next update as an uninterrupted one."""

    def apply_pending_updates(self) -> None:
        if self.pending_updates:
            steps, self.pending_updates = self.pending_updates, 0
            self.train(gradient_steps=steps, batch_size=self.batch_size)

    def collect_rollouts(self, *args, **kwargs):
        self.apply_pending_updates()
        return super().collect_rollouts(*args, **kwargs)

    def load_training_state(self, path: str) -> None:
        """Load everything ``save`` wrote that shapes the next update: the networks, the optimizers and
        the entropy coefficient (SB3's ``set_parameters`` leaves ``log_ent_coef`` at its initial value)."""
        _, parameters, tensors = load_from_zip_file(path, device=self.device)
        self.set_parameters(parameters, exact_match=True, device=self.device)
        for name, value in (tensors or {}).items():
            recursive_setattr(self, f"{name}.data", value.data)

    def _encode_batch(
        self, obs_images: th.Tensor, next_images: th.Tensor, shift_pad: int = 0
    ) -> tuple[th.Tensor, th.Tensor]:
        """Features of obs (with gradients into the encoder) and of next_obs (no gradients), each image once.

        :param shift_pad: random-shift the images here first (for buffers that do not augment while
            sampling; ``CompactDictReplayBuffer`` already returns shifted images).
        """
        batch = obs_images.shape[0]
        if shift_pad > 0:
            images = random_shift(th.cat([obs_images, next_images], dim=0), shift_pad)
            obs_images, next_images = images[:batch], images[batch:]
        if self.policy.encoder_target is not None:
            features = self.policy.encode(obs_images)
            with th.no_grad():
                next_features = self.policy.encode(next_images, target=True)
        elif self.encoder_pass == "joint":
            both = self.policy.encode(th.cat([obs_images, next_images], dim=0))
            features, next_features = both[:batch], both[batch:].detach()
        else:
            features = self.policy.encode(obs_images)
            with th.no_grad():
                next_features = self.policy.encode(next_images)
        return features, next_features

    def _buffer_shift_pad(self) -> int:
        """Hand the random shift to a ``CompactDictReplayBuffer`` (done while gathering the batch, ~free);
        return the shift ``train`` must still apply itself (other buffers). Called every ``train`` so a
        buffer from ``load_replay_buffer`` follows this model's ``augment_pad``."""
        if isinstance(self.replay_buffer, CompactDictReplayBuffer):
            self.replay_buffer.augment_pad = self.augment_pad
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
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        shift_pad = self._buffer_shift_pad()
        ent_coef_losses, ent_coefs, actor_losses, critic_losses, aux_losses = [], [], [], [], []
        for gradient_step in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            discounts = data.discounts if data.discounts is not None else self.gamma
            obs, next_obs = data.observations, data.next_observations
            features, next_features = self._encode_batch(obs[IMAGES_KEY], next_obs[IMAGES_KEY], shift_pad)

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

            current_q = self.critic(self.policy.critic_input(features, obs), data.actions)
            critic_loss = 0.5 * sum(F.mse_loss(q, target_q) for q in current_q)
            assert isinstance(critic_loss, th.Tensor)
            critic_losses.append(critic_loss.item())
            encoder_loss = critic_loss
            if self.policy.aux_head is not None:
                aux_loss = self.policy.aux_loss(features, obs)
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
                if self.policy.encoder_target is not None:
                    polyak_update(
                        self.policy.encoder.parameters(), self.policy.encoder_target.parameters(), self.encoder_tau
                    )

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if ent_coef_losses:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))
        if aux_losses:
            self.logger.record("train/aux_loss", np.mean(aux_losses))


def make_agent(
    env: GymEnv,
    *,
    learning_rate: float,
    batch_size: int,
    buffer_size: int,
    learning_starts: int,
    train_freq: int,
    gradient_steps: int,
    gamma: float,
    tau: float,
    device: str = "auto",
    seed: int,
    features_dim: int = 50,
    augment: bool = True,
    bf16: bool | Literal["auto"] = "auto",
    asymmetric: bool = True,
    tensorboard_log: str | None = None,
    verbose: int = 0,
    augment_pad: int = 4,
    encoder_pass: Literal["split", "joint"] = "split",
    target_encoder: Literal["online", "polyak"] = "online",
    channels_last: bool = True,
    available_bytes: int | None = None,
    encoder_channels: int = 32,
    encoder_strides: Sequence[int] = DEFAULT_STRIDES,
    encoder_kernel_sizes: Sequence[int] = DEFAULT_KERNEL_SIZES,
    encoder_signal: Literal["critic", "aux", "state"] = "critic",
    aux_weight: float = 1.0,
    warmup: str = "random",
    warmup_noise: float = 0.3,
    initial_ent_coef: float = 1.0,
) -> ImageSAC:
    """An ``ImageSAC`` for a dqpipe env (one env; see the module docstring for the observation contract).

    Checks that the replay buffer fits in memory first (``ConfigError`` naming the largest
    ``sac.buffer_size`` that fits), before the env is stepped.

    :param device: ``"auto"`` (CUDA if available, else CPU), ``"cpu"`` or ``"cuda"``.
    :param bf16: ``"auto"``: bf16 autocast where the device supports it natively; ``True`` asks for it
        (still off where unsupported); ``False`` fp32.
    :param augment: DrQ random shift of ``augment_pad`` pixels (done by the replay buffer while it gathers
        the batch: no measurable cost, so on by default).
    :param encoder_channels, encoder_strides, encoder_kernel_sizes: the encoder's conv stack (see
        ``dqpipe.learn.encoder``); the default 8×8 s4, 3×3, 3×3 is the fastest layout measured that keeps
        16×16 positions at 84×84.
    :param asymmetric: the critic also sees the privileged ``"target"`` pose when the env provides it.
    :param available_bytes: memory the buffer may use, for the guard (default: psutil's available).
    :param encoder_signal: ``"critic"`` (the encoder learns from the critic loss only), ``"aux"`` (and from
        an aux head regressing the privileged target pose) or ``"state"`` (the actor also reads the target).
    :param aux_weight, warmup, warmup_noise: see ``ImageSAC``.
    :param initial_ent_coef: α at the start; SAC then tunes it to the target entropy.
    """
    n_envs = env.num_envs if isinstance(env, VecEnv) else 1
    if n_envs != 1:
        raise ValueError(f"make_agent supports one env, got a VecEnv with {n_envs}")
    check_buffer_fits(env.observation_space, env.action_space, buffer_size, available_bytes=available_bytes)
    torch_device = get_device(device)
    use_bf16 = bf16_supported(torch_device) if bf16 in ("auto", True) else False
    return ImageSAC(
        SharedEncoderSACPolicy,
        env,
        learning_rate=learning_rate,
        buffer_size=buffer_size,
        learning_starts=learning_starts,
        batch_size=batch_size,
        tau=tau,
        gamma=gamma,
        train_freq=train_freq,
        gradient_steps=gradient_steps,
        replay_buffer_class=CompactDictReplayBuffer,
        replay_buffer_kwargs={"seed": seed, "augment_pad": augment_pad if augment else 0},
        policy_kwargs={
            "features_dim": features_dim,
            "asymmetric": asymmetric,
            "bf16": use_bf16,
            "channels_last": channels_last,
            "target_encoder": target_encoder,
            "encoder_channels": encoder_channels,
            "encoder_strides": tuple(encoder_strides),
            "encoder_kernel_sizes": tuple(encoder_kernel_sizes),
            "actor_sees_target": encoder_signal == "state",
            "aux_target": encoder_signal == "aux",
        },
        augment_pad=augment_pad if augment else 0,
        ent_coef=f"auto_{initial_ent_coef}",
        aux_weight=aux_weight,
        warmup=warmup,
        warmup_noise=warmup_noise,
        encoder_pass=encoder_pass,
        tensorboard_log=tensorboard_log,
        verbose=verbose,
        seed=seed,
        device=torch_device,
    )
