"""A compact replay buffer for SB3's off-policy loop: every observation is stored once, as it came.

SB3's ``DictReplayBuffer`` keeps ``obs`` and ``next_obs`` for every transition, i.e. every image twice.
Here one ring of ``buffer_size`` observation *slots* holds both: the transition that starts at slot ``i``
has its next observation in slot ``i + 1`` (mod ``buffer_size``).

Episode ends: after a terminal or truncated step SB3's VecEnv has already reset, so the next call's
``obs`` is the reset observation. The true final observation (``next_obs``, which SB3 takes from
``infos[i]["terminal_observation"]``) is stored in the slot right after the final transition, and that
slot is marked as "no transition starts here"; the reset observation goes to the slot after it. So the
terminal observation lives in the same ring instead of in a second array. Why: memory stays bounded by
``buffer_size`` slots however short the episodes are; the price is that a slot holding a terminal
observation holds no transition (a buffer of N slots with episodes of L steps holds N·L/(L+1)
transitions).

The same trick keeps the newest transition sampleable: each ``add`` also writes ``next_obs`` provisionally
to the following slot, which the next ``add`` overwrites with the identical observation. If the next
``add``'s ``obs`` differs (the env was reset without an episode end, e.g. a new ``learn()`` call after
``load``), the provisional slot is kept as that transition's final observation.

Assumes ``n_envs == 1`` (one env, no vectorised collection); raises otherwise.

Images (3-D uint8 keys, (C, H, W) in the observation space) are stored channels-last, (H, W, C) per
slot, and sampled as (B, C, H, W) tensors *viewing* channels-last memory: the encoder's convolutions
want that order, and converting channel-first uint8 to channels-last bf16 costs several times a plain
dtype conversion (``benchmarks/RESULTS.md``). ``observations[key]`` of an image key is therefore
(buffer_size, H, W, C).

bf16 images (``bf16_images``): where the encoder computes in bf16 on the CPU, image keys are stored as bf16
(the bit patterns in uint16 arrays; the integers 0..255 are exact in bf16) and sampled as bf16 tensors of the
raw 0..255 values, so the update skips converting every sampled batch (512 images: slower than gathering
them twice the bytes; ``benchmarks/RESULTS.md``). Twice the memory; pickles keep uint8 images either way,
and :meth:`CompactDictReplayBuffer.store_images_as_bf16` converts a loaded buffer in place.

DrQ random shift (``augment_pad`` > 0): ``sample`` crops every sampled image (obs and next_obs
independently) at its own random offset in [-pad, pad] pixels from the edge-replicated image while
gathering the batch, i.e. the augmentation is the batch gather itself (a few slice copies per image,
instead of a separate pad-and-crop pass) and the ring
stays unpadded (one observation per slot). Offsets come from the buffer's seeded Generator.

Flags follow SB3: ``dones`` is 1 at the last step of an episode, ``timeouts`` is 1 where that end was a
truncation (``infos[0]["TimeLimit.truncated"]``), and ``sample`` returns ``dones * (1 - timeouts)``
so a truncated episode still bootstraps from its final observation.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import psutil
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, DictReplayBuffer
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from dqpipe.errors import ConfigError

_GIB = 1024**3


def is_image_space(space: spaces.Space) -> bool:
    """Whether ``space`` is stored channels-last and augmented: a 3-D uint8 (C, H, W) Box."""
    return isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 3


def _obs_nbytes(observation_space: spaces.Dict, bf16_images: bool = False) -> int:
    """Bytes of one stored observation (all keys; image keys 2 bytes a value with ``bf16_images``)."""
    return int(sum(int(np.prod(s.shape)) * (2 if bf16_images and is_image_space(s) else np.dtype(s.dtype).itemsize)
                   for s in observation_space.spaces.values()))


def _slot_nbytes(observation_space: spaces.Dict, action_space: spaces.Space, bf16_images: bool = False) -> int:
    """Bytes one slot costs: the observation, the action (float32), reward, done and timeout (float32 each)
    and the has-transition flag (1 byte)."""
    return _obs_nbytes(observation_space, bf16_images) + 4 * get_action_dim(action_space) + 3 * 4 + 1


def uint8_to_bf16_bits(images: np.ndarray) -> np.ndarray:
    """uint8 values → the uint16 bit patterns of the same values in bf16 (exact: 0..255 need 8 significant bits,
    so the top half of the float32 is the bf16)."""
    return (images.astype(np.float32).view(np.uint32) >> 16).astype(np.uint16)


def bf16_bits_to_uint8(bits: np.ndarray) -> np.ndarray:
    """The inverse of :func:`uint8_to_bf16_bits` (for values that came from uint8)."""
    return (bits.astype(np.uint32) << 16).view(np.float32).astype(np.uint8)


def gather_shifted(store: np.ndarray, inds: np.ndarray, shifts: np.ndarray | None) -> np.ndarray:
    """(B, H, W, C) images ``store[inds]`` of a (N, H, W, C) array; with ``shifts`` (2, B) = (dy, dx) pixels,
    image i is ``store[inds[i]]`` moved by (dy, dx) with edge replication:
    out[y, x] = store[clip(y + dy), clip(x + dx)] (the DrQ shift as slice copies, no padded pass)."""
    if shifts is None:
        return store[inds]
    _, h, w, _ = store.shape
    out = np.empty((len(inds), *store.shape[1:]), dtype=store.dtype)
    for i, (slot, dy, dx) in enumerate(zip(inds.tolist(), shifts[0].tolist(), shifts[1].tolist())):
        # Rows y0:y1 of the output have a source row; the rest replicate the nearest edge row.
        y0, y1, x0, x1 = max(0, -dy), min(h, h - dy), max(0, -dx), min(w, w - dx)
        dst = out[i]
        dst[y0:y1, x0:x1] = store[slot, y0 + dy : y1 + dy, x0 + dx : x1 + dx]
        if x0 > 0:
            dst[y0:y1, :x0] = dst[y0:y1, x0 : x0 + 1]
        if x1 < w:
            dst[y0:y1, x1:] = dst[y0:y1, x1 - 1 : x1]
        if y0 > 0:
            dst[:y0] = dst[y0 : y0 + 1]
        if y1 < h:
            dst[y1:] = dst[y1 - 1 : y1]
    return out


class CompactDictReplayBuffer(DictReplayBuffer):
    """SB3-compatible Dict replay buffer storing each observation once (see the module docstring).

    Pass as ``replay_buffer_class`` to an SB3 off-policy algorithm. Subclasses ``DictReplayBuffer`` only
    so that SB3's ``load_replay_buffer`` type check accepts it; none of its storage is allocated.

    Args:
        buffer_size: observation slots in the ring (≥ 2).
        observation_space: a ``spaces.Dict`` (images stay in their dtype, uint8 for dqpipe).
        action_space: a ``spaces.Box``; actions are stored as float32 in [-1, 1] (SB3 scales them).
        device: torch device of the sampled tensors.
        n_envs: must be 1.
        optimize_memory_usage: must be False (this buffer is always memory-optimised).
        handle_timeout_termination: treat ``TimeLimit.truncated`` episode ends as non-terminal.
        seed: seed of the buffer's own numpy Generator used for sampling indices and shifts (pickled
            with the buffer, so a resumed run continues the same stream).
        augment_pad: DrQ random-shift range in pixels applied by ``sample`` to image keys (0: none).
            ``_get_samples`` (explicit indices) never shifts unless given ``shifts``.
        bf16_images: store image keys as bf16 and sample them as bf16 tensors of 0..255 (see the module
            docstring); False keeps them in their space's dtype (uint8).
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        seed: int | None = None,
        augment_pad: int = 0,
        bf16_images: bool = False,
    ):
        if n_envs != 1:
            raise ValueError(f"CompactDictReplayBuffer supports n_envs=1 only, got n_envs={n_envs}")
        if buffer_size < 2:
            raise ValueError(f"CompactDictReplayBuffer needs buffer_size >= 2, got {buffer_size}")
        if optimize_memory_usage:
            raise ValueError("CompactDictReplayBuffer is always memory-optimised: pass optimize_memory_usage=False")
        if not isinstance(observation_space, spaces.Dict):
            raise TypeError("CompactDictReplayBuffer needs a spaces.Dict observation space")
        if augment_pad < 0:
            raise ValueError(f"augment_pad must be >= 0 pixels, got {augment_pad}")
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=1)
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        n = buffer_size
        self.augment_pad = int(augment_pad)
        self.image_keys = tuple(k for k, space in observation_space.spaces.items() if is_image_space(space))
        self.bf16_images = bool(bf16_images)
        self.observations = {
            key: np.zeros((n, *self._stored_shape(key, space.shape)),
                          dtype=np.uint16 if self.bf16_images and key in self.image_keys else space.dtype)
            for key, space in observation_space.spaces.items()
        }
        self.actions = np.zeros((n, self.action_dim), dtype=np.float32)
        self.rewards = np.zeros(n, dtype=np.float32)
        self.dones = np.zeros(n, dtype=np.float32)
        self.timeouts = np.zeros(n, dtype=np.float32)
        # True where a transition starts (its next observation is in the following slot).
        self.has_transition = np.zeros(n, dtype=bool)
        # Slot `pos` holds the newest transition's provisional next observation.
        self._next_pending = False
        self._rng = np.random.default_rng(seed)

    def _stored_shape(self, key: str, shape: tuple[int, ...]) -> tuple[int, ...]:
        if key in self.image_keys:
            c, h, w = shape
            return (h, w, c)
        return tuple(shape)

    def _as_stored(self, key: str, value: np.ndarray) -> np.ndarray:
        """One observation's ``key`` (any leading n_envs=1 axis) in the ring's per-slot layout."""
        space_shape = self.obs_shape[key]
        value = np.asarray(value).reshape(space_shape)
        if key not in self.image_keys:
            return value
        value = value.transpose(1, 2, 0)
        return uint8_to_bf16_bits(value) if self.bf16_images else value

    # -- size -------------------------------------------------------------------------------------

    def nbytes(self) -> int:
        """Bytes held by the buffer's arrays."""
        arrays = [*self.observations.values(), self.actions, self.rewards, self.dones, self.timeouts]
        return int(sum(a.nbytes for a in arrays) + self.has_transition.nbytes)

    @staticmethod
    def estimate_nbytes(observation_space: spaces.Dict, action_space: spaces.Space, buffer_size: int,
                        bf16_images: bool = False) -> int:
        """Bytes a buffer of ``buffer_size`` slots will hold, without allocating it."""
        return int(buffer_size) * _slot_nbytes(observation_space, action_space, bf16_images)

    def store_images_as_bf16(self, bf16: bool) -> None:
        """Switch the image storage to bf16 (True) or back to uint8 (False), converting what it holds."""
        bf16 = bool(bf16)
        if bf16 == getattr(self, "bf16_images", False):
            return
        convert = uint8_to_bf16_bits if bf16 else bf16_bits_to_uint8
        for key in self.image_keys:
            self.observations[key] = convert(self.observations[key])
        self.bf16_images = bf16

    def n_transitions(self) -> int:
        """Sampleable transitions now in the buffer."""
        return int(self.has_transition.sum())

    # -- writing ----------------------------------------------------------------------------------

    def _write_obs(self, slot: int, obs: dict[str, np.ndarray]) -> None:
        for key, store in self.observations.items():
            store[slot] = self._as_stored(key, obs[key])

    def _slot_equals(self, slot: int, obs: dict[str, np.ndarray]) -> bool:
        return all(
            np.array_equal(store[slot], self._as_stored(key, obs[key]))
            for key, store in self.observations.items()
        )

    def continues_from(self, obs: dict[str, np.ndarray]) -> bool:
        """Whether ``obs`` (leading n_envs=1 axis) is the newest transition's next observation, not yet followed
        by another: the collection loop resumes from it without cutting the episode."""
        return self._next_pending and self._slot_equals(self.pos, obs)

    def _advance(self, slot: int) -> int:
        """Index after ``slot``; marks the ring full once its last slot has been written."""
        if slot == self.buffer_size - 1:
            self.full = True
        return (slot + 1) % self.buffer_size

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store one transition from SB3's collection loop (arrays with a leading n_envs=1 axis).

        ``next_obs`` is the true next observation: at an episode end SB3 has already swapped in
        ``infos[0]["terminal_observation"]``.
        """
        slot = self.pos
        if self._next_pending and not self._slot_equals(slot, obs):
            # The env was reset mid-episode: keep the provisional slot as the final observation.
            slot = self._advance(slot)
        self._write_obs(slot, obs)
        episode_end = bool(np.asarray(done).reshape(-1)[0])
        truncated = bool(infos[0].get("TimeLimit.truncated", False)) if self.handle_timeout_termination else False
        self.actions[slot] = np.asarray(action, dtype=np.float32).reshape(self.action_dim)
        self.rewards[slot] = float(np.asarray(reward).reshape(-1)[0])
        self.dones[slot] = float(episode_end)
        self.timeouts[slot] = float(episode_end and truncated)
        self.has_transition[slot] = True

        next_slot = self._advance(slot)
        self._write_obs(next_slot, next_obs)
        self.has_transition[next_slot] = False  # the oldest transition, if any, is overwritten here
        if episode_end:
            # The terminal observation stays; the reset observation goes to the slot after it.
            self.pos = self._advance(next_slot)
            self._next_pending = False
        else:
            self.pos = next_slot
            self._next_pending = True

    def reset(self) -> None:
        super().reset()
        self.has_transition[:] = False
        self._next_pending = False

    # -- reading ----------------------------------------------------------------------------------

    def _filled(self) -> int:
        return self.buffer_size if self.full else self.pos + int(self._next_pending)

    def sample_indices(self, batch_size: int) -> np.ndarray:
        """``batch_size`` slot indices drawn uniformly (with replacement) among sampleable transitions."""
        filled = self._filled()
        if filled == 0 or not self.has_transition[:filled].any():
            raise ValueError("the replay buffer holds no transition yet: add some before sampling")
        inds = self._rng.integers(0, filled, size=batch_size)
        bad = ~self.has_transition[inds]
        while bad.any():  # rejection: terminal-only slots are ~1/episode_length of the ring
            inds[bad] = self._rng.integers(0, filled, size=int(bad.sum()))
            bad = ~self.has_transition[inds]
        return inds

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> DictReplayBufferSamples:  # type: ignore[override]
        """A uniform batch; image keys randomly shifted by up to ``augment_pad`` pixels when it is > 0."""
        inds = self.sample_indices(batch_size)
        shifts = None
        if getattr(self, "augment_pad", 0) > 0:
            pad = self.augment_pad
            # (obs | next_obs, dy | dx, sample), each in [-pad, pad]
            shifts = self._rng.integers(-pad, pad + 1, size=(2, 2, batch_size))
        return self._get_samples(inds, env=env, shifts=shifts)

    def _gather_images(self, key: str, inds: np.ndarray, shifts: np.ndarray | None) -> np.ndarray:
        """(B, H, W, C) images of slots ``inds``, shifted as :func:`gather_shifted` says."""
        return gather_shifted(self.observations[key], inds, shifts)

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None, shifts: np.ndarray | None = None
    ) -> DictReplayBufferSamples:
        """Transitions starting at slots ``batch_inds``; ``shifts`` (2, 2, B): per-sample (dy, dx) pixel
        shifts of the images of obs ([0]) and next_obs ([1]), or None for unshifted images."""
        next_inds = (batch_inds + 1) % self.buffer_size

        def gather(inds: np.ndarray, which: int) -> dict[str, np.ndarray]:
            return {
                k: self._gather_images(k, inds, None if shifts is None else shifts[which])
                if k in self.image_keys else v[inds]
                for k, v in self.observations.items()
            }

        obs = self._normalize_obs(gather(batch_inds, 0), env)
        next_obs = self._normalize_obs(gather(next_inds, 1), env)
        assert isinstance(obs, dict) and isinstance(next_obs, dict)
        terminated = self.dones[batch_inds] * (1.0 - self.timeouts[batch_inds])
        rewards = self._normalize_reward(self.rewards[batch_inds].reshape(-1, 1), env)
        # Fancy indexing already copied: hand the arrays to torch without a second copy.
        return DictReplayBufferSamples(
            observations=self._obs_to_torch(obs),
            actions=self.to_torch(self.actions[batch_inds], copy=False),
            next_observations=self._obs_to_torch(next_obs),
            dones=self.to_torch(terminated.reshape(-1, 1), copy=False),
            rewards=self.to_torch(np.asarray(rewards, dtype=np.float32), copy=False),
        )


    def _obs_to_torch(self, obs: dict[str, np.ndarray]) -> dict[str, th.Tensor]:
        """Tensors without a copy; image keys as (B, C, H, W) views of the (B, H, W, C) arrays
        (channels_last memory order)."""
        out = {}
        for k, v in obs.items():
            if k not in self.image_keys:
                out[k] = self.to_torch(v, copy=False)
                continue
            images = th.from_numpy(v)
            if getattr(self, "bf16_images", False):
                images = images.view(th.bfloat16)
            out[k] = images.to(self.device).permute(0, 3, 1, 2)
        return out

    def __getstate__(self) -> dict[str, Any]:
        """Pickle with uint8 images whatever the storage (half the bytes of bf16, and loadable either way)."""
        state = self.__dict__.copy()
        if getattr(self, "bf16_images", False):
            state["observations"] = {k: bf16_bits_to_uint8(v) if k in self.image_keys else v
                                     for k, v in self.observations.items()}
            state["bf16_images"] = False
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickle (uint8 images; :meth:`store_images_as_bf16` switches); buffers pickled before channels-last
        image storage get their images transposed."""
        self.__dict__.update(state)
        self.bf16_images = state.get("bf16_images", False)
        if "image_keys" not in state:
            self.image_keys = tuple(k for k, s in self.observation_space.spaces.items() if is_image_space(s))
            for key in self.image_keys:
                self.observations[key] = np.ascontiguousarray(self.observations[key].transpose(0, 2, 3, 1))
        if "augment_pad" not in state:
            self.augment_pad = 0


def check_buffer_fits(
    observation_space: spaces.Dict,
    action_space: spaces.Space,
    buffer_size: int,
    available_bytes: int | None = None,
    usable_fraction: float = 0.8,
    bf16_images: bool = False,
) -> int:
    """Refuse a replay buffer that would not fit in memory, before any env step.

    Args:
        bf16_images: the buffer will store its images as bf16 (twice the bytes).
        available_bytes: memory available to the run in bytes; default psutil's available memory.
        usable_fraction: share of the available memory the buffer may take (the rest is left for
            the simulator, torch and the OS).
    Returns:
        the buffer's bytes when it fits.
    :raises ConfigError: naming the largest ``sac.buffer_size`` that fits.
    """
    if available_bytes is None:
        available_bytes = int(psutil.virtual_memory().available)
    needed = CompactDictReplayBuffer.estimate_nbytes(observation_space, action_space, buffer_size, bf16_images)
    budget = usable_fraction * available_bytes
    if needed > budget:
        largest = int(budget // _slot_nbytes(observation_space, action_space, bf16_images))
        raise ConfigError(
            f"sac.buffer_size={buffer_size} needs {needed / _GIB:.1f} GiB but {available_bytes / _GIB:.1f} GiB "
            f"are available ({usable_fraction:.0%} usable for the replay buffer): use sac.buffer_size <= {largest}"
        )
    return needed
