"""The networks of image SAC: one image encoder shared by the actor and the critics, their heads, and the
policy object SB3's ``SAC`` drives (``SharedEncoderSACPolicy``).

- The critic loss trains the encoder (the critic optimizer holds the encoder's parameters); the actor
  gets detached features, so its loss never reaches the encoder.
- Target critics: Polyak-averaged copies of the Q heads only; next-state features come from the online
  encoder under ``no_grad`` (DrQ-v2's choice).
- Optional bf16 autocast (CPU needs oneDNN bf16, e.g. AMX; CUDA needs bf16 support) for the conv stack
  and its linear layer; master weights, LayerNorm, the MLP heads and all losses stay fp32.
- Asymmetric critic: when the observation has a privileged ``"target"`` key (the true target pose), the
  critic sees it (with the target relative to the TCP); the actor does not.
- Encoder signal: an optional aux head regresses the target relative to the TCP from the image features and
  the TCP pose (its loss trains the encoder beside the critic's), and the actor reads that estimate.

Observation contract: ``spaces.Dict`` with ``"images"`` uint8 (C, H, W) and float vector keys: ``"tcp"``
(for dqpipe: TCP position in metres and the first two columns of its rotation matrix, robot base frame,
9-D) and the optional privileged ``"target"`` in the same form. Actions: ``spaces.Box`` in [-1, 1].
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import Schedule
from torch import nn
from torch.nn import functional as F

from dqpipe.learn.encoder import DEFAULT_KERNEL_SIZES, DEFAULT_STRIDES, ImageEncoder

IMAGES_KEY = "images"
PRIVILEGED_KEYS = ("target",)
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SB3's SAC bounds
ERROR_POSITION_SCALE = 10.0  # target-minus-TCP position in decimetres: it then spreads like the rotation columns' differences
AUX_FRAMES = ("base", "tcp")
POSE_DIM = 9  # position and the first two rotation columns: the form that aux_frame "tcp" composes


def _rotation(pose: th.Tensor) -> th.Tensor:
    """(N, 9) pose features → (N, 3, 3) rotation: the two columns given and their cross product."""
    x, y = pose[:, 3:6], pose[:, 6:9]
    return th.stack([x, y, th.linalg.cross(x, y)], dim=2)


def pose_in_frame(pose: th.Tensor, frame: th.Tensor) -> th.Tensor:
    """(N, 9) pose features (any length unit) expressed in the frame of the (N, 9) ``frame`` pose, both
    given in the same (base) frame: position R_fᵀ(p − p_f) and rotation columns R_fᵀ·c."""
    rotation_t = _rotation(frame).transpose(1, 2)
    parts = (pose[:, :3] - frame[:, :3], pose[:, 3:6], pose[:, 6:9])
    return th.cat([th.einsum("nij,nj->ni", rotation_t, part) for part in parts], dim=1)


def pose_from_frame(relative: th.Tensor, frame: th.Tensor) -> th.Tensor:
    """Inverse of :func:`pose_in_frame`: (N, 9) pose features given in ``frame``'s frame → in the base frame
    (p_f + R_f·p, R_f·c). Linear in ``relative``, which need not be a rotation (a regression's estimate)."""
    rotation = _rotation(frame)
    parts = [th.einsum("nij,nj->ni", rotation, relative[:, i:i + 3]) for i in (0, 3, 6)]
    parts[0] = parts[0] + frame[:, :3]
    return th.cat(parts, dim=1)


@functools.cache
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

    On CPU the crops are numpy slice copies (torch's uint8 ``index_select`` on the H/W axes is much
    slower there); on other devices one gather from an unfolded view.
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

    Args:
        features_dim: image feature length.
        net_arch: hidden layers of the actor and of each Q MLP.
        encoder_channels, encoder_strides, encoder_kernel_sizes, encoder_pool, encoder_image_groups: see
            ``ImageEncoder`` (``pool``, ``image_groups``).
        asymmetric: let the critic see the privileged keys (``"target"``) when present.
        bf16: bf16 autocast for the encoder's conv stack and linear layer (fp32 master weights).
        channels_last: NHWC activations in the encoder.
        actor_sees_target: the actor also reads the privileged target, relative to the TCP (the
            state-based check).
        aux_target: an auxiliary linear head on the image features that regresses the privileged
            target relative to the TCP (``target_error``); its loss trains the encoder beside the critic's, so the features must
            locate the object (Pinto et al. 2017's state-predicting bottleneck), and the actor reads its
            estimate. Only the loss reads the true target: at test time the estimate comes from the images.
        aux_frame: the frame the aux head estimates the target in, ``"base"`` or ``"tcp"`` (then composed
            with the known TCP pose; needs 9-D poses).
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
        n_critics: int = 2,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        use_sde: bool = False,
        encoder_kernel_sizes: Sequence[int] = DEFAULT_KERNEL_SIZES,
        actor_sees_target: bool = False,
        aux_target: bool = False,
        aux_frame: str = "base",
        encoder_pool: str = "flatten",
        encoder_image_groups: int = 1,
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
        self.features_dim = features_dim
        self.net_arch = tuple(net_arch)
        self.encoder_channels = encoder_channels
        self.encoder_strides = tuple(encoder_strides)
        self.encoder_kernel_sizes = tuple(encoder_kernel_sizes)
        self.encoder_pool, self.encoder_image_groups = encoder_pool, encoder_image_groups
        self.asymmetric = asymmetric
        self.bf16 = bf16
        self.channels_last = channels_last
        self.n_critics = n_critics

        vector_keys = sorted(k for k in observation_space.spaces if k != IMAGES_KEY)
        privileged = [k for k in vector_keys if k in PRIVILEGED_KEYS]
        if (actor_sees_target or aux_target) and not privileged:
            raise ValueError("actor_sees_target and aux_target need the privileged 'target' key in the observation")
        if privileged and observation_space.spaces.get("tcp", None) is not None:
            if observation_space.spaces["tcp"].shape != observation_space.spaces["target"].shape:
                raise ValueError("the 'tcp' and 'target' keys must have the same shape (the policy uses their difference)")
        self.actor_sees_target, self.aux_target = actor_sees_target, aux_target
        if aux_frame not in AUX_FRAMES:
            raise ValueError(f"aux_frame must be one of {AUX_FRAMES}, got {aux_frame!r}")
        if aux_target and aux_frame == "tcp" and observation_space.spaces["target"].shape != (POSE_DIM,):
            raise ValueError(f"aux_frame 'tcp' needs {POSE_DIM}-D poses (position, two rotation columns)")
        self.aux_frame = aux_frame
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
            pool=encoder_pool,
            image_groups=encoder_image_groups,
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
        self.aux_head: nn.Linear | None = None
        if aux_target:
            # It estimates the target pose itself, and the TCP pose (known) is subtracted: the image features
            # only have to hold where the target is. Regressing target − TCP from the features alone also
            # asked them for the TCP pose, and on several objects they learned neither (aux loss flat at 0.15,
            # benchmarks/RESULTS.md). A learned weight on the TCP input would need −10 (decimetres) per
            # coordinate, out of Adam's reach in a run at a 3e-4 step. For the same reason the head estimates the
            # target relative to its running mean (the table's spawn region sits 5 dm from the base).
            self.aux_head = nn.Linear(features_dim, error_dim)
            self.register_buffer("aux_target_mean", th.zeros(error_dim))
            self.register_buffer("aux_target_count", th.zeros((), dtype=th.long))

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
            encoder_pool=self.encoder_pool,
            encoder_image_groups=self.encoder_image_groups,
            asymmetric=self.asymmetric,
            bf16=self.bf16,
            channels_last=self.channels_last,
            n_critics=self.n_critics,
            actor_sees_target=self.actor_sees_target,
            aux_target=self.aux_target,
            aux_frame=self.aux_frame,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            lr_schedule=self._dummy_schedule,  # type: ignore[attr-defined]
        )
        return data

    @staticmethod
    def _dummy_schedule(_: float) -> float:
        return 0.0

    # -- pieces the training step composes ---------------------------------------------------------

    def encode(self, images: th.Tensor) -> th.Tensor:
        """uint8 (N, C, H, W) images → fp32 (N, features_dim) features."""
        return self.encoder(images, bf16=self.bf16 and bf16_supported(images.device.type))

    @staticmethod
    def scaled_pose(pose: th.Tensor) -> th.Tensor:
        """A ``tcp``/``target`` pose vector with its position part in decimetres (ERROR_POSITION_SCALE)."""
        pose = pose.float().flatten(1)
        return th.cat([pose[:, :3] * ERROR_POSITION_SCALE, pose[:, 3:]], dim=1)

    @classmethod
    def target_error(cls, obs: dict[str, th.Tensor]) -> th.Tensor:
        """``target − tcp`` feature-wise, the position part in decimetres (ERROR_POSITION_SCALE)."""
        return cls.scaled_pose(obs["target"]) - cls.scaled_pose(obs["tcp"])

    def actor_input(self, features: th.Tensor, obs: dict[str, th.Tensor]) -> th.Tensor:
        inputs = [features, *(obs[k].float().flatten(1) for k in self.actor_keys)]
        if self.actor_sees_target:
            inputs.append(self.target_error(obs))
        elif self.aux_head is not None:
            inputs.append(self.aux_estimate(features, obs).detach())  # from the images (and the TCP), never the target
        return th.cat(inputs, dim=1)

    def critic_input(self, features: th.Tensor, obs: dict[str, th.Tensor]) -> th.Tensor:
        inputs = [features, *(obs[k].float().flatten(1) for k in self.critic_keys)]
        if "target" in self.critic_keys:
            inputs.append(self.target_error(obs))
        return th.cat(inputs, dim=1)

    def aux_head_target(self, obs: dict[str, th.Tensor]) -> th.Tensor:
        """What the aux head regresses (about its running mean): the target pose scaled as
        :meth:`scaled_pose`, in the base frame or, for ``aux_frame`` "tcp", in the TCP's frame."""
        target = self.scaled_pose(obs["target"])
        return pose_in_frame(target, self.scaled_pose(obs["tcp"])) if self.aux_frame == "tcp" else target

    def aux_estimate(self, features: th.Tensor, obs: dict[str, th.Tensor]) -> th.Tensor:
        """Estimate of :meth:`target_error`: the aux head's target pose (from the image features, about the
        running mean of :meth:`aux_head_target`; for ``aux_frame`` "tcp" composed with the known TCP pose)
        minus the TCP pose."""
        tcp = self.scaled_pose(obs["tcp"])
        estimate = self.aux_head(features) + self.aux_target_mean
        if self.aux_frame == "tcp":
            estimate = pose_from_frame(estimate, tcp)
        return estimate - tcp

    def aux_loss(self, features: th.Tensor, obs: dict[str, th.Tensor]) -> th.Tensor:
        """MSE of :meth:`aux_estimate` against the true :meth:`target_error` (in the base frame: a rotation
        keeps the squared error, so it is the TCP-frame error too); updates the running mean of
        :meth:`aux_head_target` (the plain mean of the first 100 batches, then an exponential one, rate 0.01)."""
        with th.no_grad():
            self.aux_target_count += 1
            rate = max(0.01, 1.0 / float(self.aux_target_count))
            self.aux_target_mean.lerp_(self.aux_head_target(obs).mean(0), rate)
        return F.mse_loss(self.aux_estimate(features, obs), self.target_error(obs))

    def forward(self, obs: dict[str, th.Tensor], deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: dict[str, th.Tensor], deterministic: bool = False) -> th.Tensor:  # type: ignore[override]
        features = self.encode(observation[IMAGES_KEY])
        return self.actor(self.actor_input(features, observation), deterministic=deterministic)

    def set_training_mode(self, mode: bool) -> None:
        self.train(mode)
        self.critic_target.train(False)
