"""The image SAC learner: compact buffer, memory guard, shared-encoder SAC on SB3's machinery.

``point_env.PointReachEnv`` is a test double for dqpipe's observation *space* only (6×24×24 uint8 images, 7-D
tcp, privileged 7-D target).
"""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st
from point_env import IMG, PointReachEnv
from stable_baselines3.common.buffers import DictReplayBuffer
from torch.nn import functional as F

from dqpipe.config import load_params
from dqpipe.errors import ConfigError
from dqpipe.learn.agent import ImageSAC, make_agent
from dqpipe.learn.buffer import CompactDictReplayBuffer, check_buffer_fits
from dqpipe.learn.encoder import ImageEncoder, SpatialMoments, smallest_image
from dqpipe.learn.policy import (
    SharedEncoderSACPolicy,
    pose_from_frame,
    pose_in_frame,
    random_shift,
)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny tensors: a second OpenMP thread only adds spin-waiting on a shared 2-core machine."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


ROOT = Path(__file__).resolve().parents[1]
SMALL_SAC = dict(
    learning_rate=1e-3, batch_size=16, buffer_size=400, learning_starts=40, train_freq=1, gradient_steps=1,
    gamma=0.95, tau=0.05, device="cpu", features_dim=16,
)


def _agent(env: gym.Env, seed: int = 0, available_bytes=None, **overrides) -> ImageSAC:
    """A small agent: params.yaml's ``sac`` with SMALL_SAC and ``overrides`` (any SacParams field)."""
    sac = dataclasses.replace(load_params(ROOT / "params.yaml").sac, **{**SMALL_SAC, **overrides})
    return make_agent(env, sac, seed, available_bytes=available_bytes)


# -- buffer -----------------------------------------------------------------------------------------


def _tagged_obs(space: spaces.Dict, tag: int) -> dict[str, np.ndarray]:
    """An observation (leading n_envs=1 axis) whose every value encodes ``tag``."""
    return {
        "images": np.full((1, *IMG), tag % 256, np.uint8),
        "tcp": np.full((1, 7), tag, np.float32),
        "target": np.full((1, 7), -tag, np.float32),
    }


def test_compact_buffer_memory_is_one_observation_per_slot():
    space = PointReachEnv().observation_space
    action_space = spaces.Box(-1, 1, (6,), np.float32)
    obs_bytes = sum(int(np.prod(s.shape)) * s.dtype.itemsize for s in space.spaces.values())
    buf = CompactDictReplayBuffer(1000, space, action_space, device="cpu")
    assert buf.nbytes() == CompactDictReplayBuffer.estimate_nbytes(space, action_space, 1000)
    assert buf.nbytes() <= 1.05 * obs_bytes * 1000
    sb3 = DictReplayBuffer(1000, space, action_space, device="cpu")
    sb3_bytes = sum(a.nbytes for a in [*sb3.observations.values(), *sb3.next_observations.values()])
    assert sb3_bytes == 2 * obs_bytes * 1000  # what the compact buffer halves


def test_next_obs_by_index_across_episode_ends_resets_and_ring_wraparound():
    """Feed transitions the way SB3's loop does (terminal obs as next_obs at episode ends) through a
    7-slot ring several times over; every sampleable transition must be one that was added, with its
    own next obs, reward and termination flag, and the newest ones must all be there."""
    space = PointReachEnv().observation_space
    buf = CompactDictReplayBuffer(7, space, spaces.Box(-1, 1, (3,), np.float32), device="cpu", seed=0)
    # (kind of step end) per step; ids: obs of step k is tag 10k, the terminal obs of an end is 10k+5.
    ends = ["", "", "term", "", "trunc", "", "", "", "term", "reset", "", "trunc", "trunc", "", "", "", "term"]
    added = {}  # obs tag → (next tag, reward, terminated flag as sampled)
    order = []
    tag = 0
    for k, end in enumerate(ends):
        obs_tag = tag
        episode_end = end in ("term", "trunc")
        next_tag = obs_tag + 5 if episode_end else obs_tag + 10
        infos = [{"TimeLimit.truncated": end == "trunc"}]
        buf.add(
            _tagged_obs(space, obs_tag), _tagged_obs(space, next_tag), np.full((1, 3), 0.1, np.float32),
            np.array([float(k)]), np.array([episode_end]), infos,
        )
        added[obs_tag] = (next_tag, float(k), 1.0 if end == "term" else 0.0)
        order.append(obs_tag)
        # After an end the env resets (new tag); "reset" = env reset without an episode end.
        tag = obs_tag + 10 if not episode_end and end != "reset" else obs_tag + 1000
        if end == "reset":
            added[obs_tag] = (next_tag, float(k), 0.0)

    valid = np.flatnonzero(buf.has_transition)
    batch = buf._get_samples(valid)
    seen = []
    for i in range(len(valid)):
        obs_tag = int(batch.observations["tcp"][i, 0])
        next_tag, reward, terminated = added[obs_tag]
        assert int(batch.next_observations["tcp"][i, 0]) == next_tag
        assert int(batch.next_observations["target"][i, 0]) == -next_tag
        assert int(batch.next_observations["images"][i, 0, 0, 0]) == next_tag % 256
        assert float(batch.rewards[i, 0]) == reward
        assert float(batch.dones[i, 0]) == terminated  # truncation is not termination
        seen.append(obs_tag)
    assert buf.full
    # The buffer holds exactly the newest transitions, the last one included.
    assert sorted(seen, key=order.index) == order[-len(seen) :]
    assert len(seen) >= 3
    drawn = buf.sample(64)
    assert set(drawn.observations["tcp"][:, 0].int().tolist()) <= set(seen)


def test_buffer_truncation_and_termination_flags_through_sb3_collection():
    env = PointReachEnv(max_steps=5, success_m=0.0)  # never succeeds: every episode is truncated
    model = _agent(env, learning_starts=1000)
    model.learn(12)
    buf = model.replay_buffer
    ends = np.flatnonzero(buf.dones[: buf.pos] > 0)
    assert len(ends) == 2 and np.all(buf.timeouts[ends] == 1)
    sample = buf._get_samples(ends)
    assert th.all(sample.dones == 0)  # truncated: bootstrap from the true final obs
    # the true final obs (not the reset obs) follows the last step
    assert not th.equal(sample.next_observations["tcp"], buf._get_samples(ends + 2).observations["tcp"])


def test_memory_guard_names_the_largest_buffer_that_fits():
    env = PointReachEnv()
    action_space = env.action_space
    with pytest.raises(ConfigError, match=r"sac\.buffer_size=10000000 needs .* GiB but 1\.0 GiB are available") as err:
        check_buffer_fits(env.observation_space, action_space, 10_000_000, available_bytes=1024**3)
    largest = int(str(err.value).rsplit("<=", 1)[1])
    assert check_buffer_fits(env.observation_space, action_space, largest, available_bytes=1024**3) > 0
    with pytest.raises(ConfigError):
        check_buffer_fits(env.observation_space, action_space, largest + 1, available_bytes=1024**3)
    with pytest.raises(ConfigError, match="use sac.buffer_size <="):
        _agent(env, buffer_size=10_000_000, available_bytes=1024**3)
    with pytest.raises(ConfigError, match=r"sac.encoder_channels=32 must be a multiple of the 3 cameras .*use 33"):
        _agent(env, encoder_pool="keypoints", encoder_channels=32)
    assert env.n_env_steps == 0  # refused before any env step


def test_images_too_small_for_the_encoder_are_refused_naming_the_smallest_size():
    """Regression: scene.camera_resolution=8 passed validation, then pre-training died in the encoder with a
    ValueError traceback whose fix ("use fewer layers") names no param."""
    assert smallest_image((4, 1, 1), (8, 3, 3), "flatten") == 24 and smallest_image((4, 1, 1), (8, 3, 3), "keypoints") == 32
    for pool, resolution, needed in (("flatten", 16, 24), ("keypoints", 24, 32)):
        env = PointReachEnv(image_shape=(6, resolution, resolution))
        with pytest.raises(ConfigError, match=rf"scene.camera_resolution={resolution} is too small .* use at least {needed}$"):
            _agent(env, encoder_pool=pool, encoder_channels=33)
        assert env.n_env_steps == 0
    _agent(PointReachEnv(image_shape=(6, 24, 24)))  # the smallest size itself is enough


# -- encoder and augmentation -----------------------------------------------------------------------


def test_encoder_is_resolution_generic():
    for shape in [(6, 24, 24), (6, 84, 84), (2, 64, 48)]:
        enc = ImageEncoder(shape, features_dim=10)
        out = enc(th.randint(0, 256, (3, *shape), dtype=th.uint8))
        assert out.shape == (3, 10) and out.dtype == th.float32 and out.abs().max() <= 1
    assert ImageEncoder((6, 84, 84)).output_hw == (16, 16)  # the default keeps 16×16 positions at 84 px
    with pytest.raises(ValueError, match="flatten needs conv maps of at least 1x1 positions, these leave 0x0: use images "
                                         "of at least 24 px"):
        ImageEncoder((6, 8, 8))  # the layers' sizes 1, -1, -3: printed as 0, not negative
    with pytest.raises(ValueError, match="one entry per conv layer"):
        ImageEncoder((6, 84, 84), strides=(2, 1), kernel_sizes=(3, 3, 3))


def test_encoder_gives_the_same_features_for_either_memory_order():
    enc = ImageEncoder((6, 84, 84), features_dim=10)
    images = th.randint(0, 256, (4, 6, 84, 84), dtype=th.uint8)
    nhwc = images.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)  # what the buffer hands out
    assert nhwc.is_contiguous(memory_format=th.channels_last)
    for bf16 in (False, True):
        th.testing.assert_close(enc(nhwc, bf16=bf16), enc(images, bf16=bf16), rtol=0, atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(st.floats(-0.8, 0.8), st.floats(-0.8, 0.8), st.floats(0.0, np.pi))
def test_spatial_moments_give_a_blob_s_position_and_orientation(x0, y0, angle):
    """A sharp elongated blob at (x0, y0) along ``angle``: the softmax's mean is the blob's centre and its
    covariance's main axis the blob's direction, modulo a half turn (the symmetry of a grasp)."""
    size = 41
    ys, xs = th.meshgrid(th.linspace(-1, 1, size), th.linspace(-1, 1, size), indexing="ij")
    along = (xs - x0) * np.cos(angle) + (ys - y0) * np.sin(angle)
    across = -(xs - x0) * np.sin(angle) + (ys - y0) * np.cos(angle)
    logits = -(along / 0.15) ** 2 - (across / 0.03) ** 2  # a log-Gaussian: the softmax (temperature 1) is the blob
    mean_x, mean_y, xx, xy, yy = SpatialMoments(1, size, size)(logits[None, None]).squeeze(0).tolist()
    assert abs(mean_x - x0) < 0.01 and abs(mean_y - y0) < 0.01
    main_axis = 0.5 * np.arctan2(2 * xy, xx - yy)
    assert abs(np.angle(np.exp(2j * (main_axis - angle)))) < 0.05  # the doubled angle: a half turn is the same


def test_keypoints_encoder_gives_each_camera_its_own_convolutions():
    """With the keypoints pool, one camera's images change only that camera's moments (grouped convs)."""
    th.manual_seed(0)
    enc = ImageEncoder((6, 84, 84), features_dim=10, channels=12, pool="keypoints", image_groups=3)
    images = th.randint(0, 256, (2, 6, 84, 84), dtype=th.uint8)
    changed = images.clone()
    changed[:, 2:4] = th.randint(0, 256, (2, 2, 84, 84), dtype=th.uint8)  # the second camera only
    moments = [enc.moments(enc.convs(x.float())) for x in (images, changed)]  # (B, 5 x 12), moment-major
    per_camera = [m.view(2, 5, 3, 4) for m in moments]
    th.testing.assert_close(per_camera[0][:, :, [0, 2]], per_camera[1][:, :, [0, 2]])
    assert not th.allclose(per_camera[0][:, :, 1], per_camera[1][:, :, 1])
    out = enc(images)
    assert out.shape == (2, 10) and out.abs().max() <= 1
    assert enc(images, bf16=True).shape == (2, 10)
    with pytest.raises(ValueError, match="must divide by the 3 images"):
        ImageEncoder((6, 84, 84), channels=32, pool="keypoints", image_groups=3)
    with pytest.raises(ValueError, match="pool must be one of"):
        ImageEncoder((6, 84, 84), pool="mean")
    with pytest.raises(ValueError, match="keypoints needs conv maps of at least 3x3 positions, these leave 1x1: "
                                         "use images of at least 32 px"):
        ImageEncoder((6, 24, 24), channels=12, pool="keypoints", image_groups=3)  # 1x1 maps


def test_keypoints_encoder_learns_where_a_bright_spot_is():
    """Regressed on images of one camera whose bright spot sits at a random (x, y), the keypoints encoder and a
    linear head locate the spot (the moments are differentiable in the conv weights and the temperature)."""
    th.manual_seed(0)
    rng = np.random.default_rng(0)
    size = 48
    enc = ImageEncoder((6, size, size), features_dim=16, channels=12, pool="keypoints", image_groups=3)
    head = th.nn.Linear(16, 2)
    optimizer = th.optim.Adam([*enc.parameters(), *head.parameters()], lr=3e-3)

    def batch(n):
        xy = rng.uniform(0.2, 0.8, (n, 2))
        images = rng.integers(0, 60, (n, 6, size, size)).astype(np.uint8)
        for i, (x, y) in enumerate((size * xy).astype(int)):
            images[i, 0:2, y - 2:y + 2, x - 2:x + 2] = 255  # the first camera only
        return th.as_tensor(images), th.as_tensor(xy, dtype=th.float32)

    for _ in range(300):
        images, xy = batch(32)
        loss = F.mse_loss(head(enc(images)), xy)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    images, xy = batch(256)
    with th.no_grad():
        residual = (F.mse_loss(head(enc(images)), xy) / xy.var(0).mean()).item()
    assert residual < 0.1, residual


def _assert_edge_replicated_shifts(original: th.Tensor, shifted: th.Tensor, pad: int) -> set[tuple[int, int]]:
    """Every shifted image is its original moved by one (dy, dx) in [-pad, pad] with edge replication;
    returns the shifts seen."""
    h, w = original.shape[-2:]
    padded = th.nn.functional.pad(original.float(), (pad, pad, pad, pad), mode="replicate")
    shifts = set()
    for i in range(len(original)):
        matches = [
            (dy, dx) for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)
            if th.equal(padded[i, :, dy : dy + h, dx : dx + w], shifted[i].float())
        ]
        assert matches, i
        shifts.add(matches[0])
    return shifts


def test_random_shift_is_a_per_sample_edge_replicated_shift():
    th.manual_seed(0)
    images = th.randint(0, 256, (32, 2, 12, 12), dtype=th.uint8)
    assert len(_assert_edge_replicated_shifts(images, random_shift(images, 2), 2)) > 5  # per-sample


def test_buffer_sample_shifts_each_image_while_gathering():
    """augment_pad > 0: sampled images are per-sample edge-replicated shifts of the stored ones, obs and
    next_obs shifted independently, vector keys untouched; explicit-index reads stay unshifted."""
    space = PointReachEnv().observation_space
    buf = CompactDictReplayBuffer(50, space, spaces.Box(-1, 1, (3,), np.float32), device="cpu", seed=0,
                                  augment_pad=2)
    rng = np.random.default_rng(1)

    def obs_of_step(k: int) -> dict[str, np.ndarray]:  # one episode: slot k holds step k's obs
        return {"images": np.random.default_rng(k).integers(0, 256, (1, *IMG), dtype=np.uint8),
                "tcp": np.full((1, 7), k, np.float32), "target": np.zeros((1, 7), np.float32)}

    for k in range(49):
        buf.add(obs_of_step(k), obs_of_step(k + 1), rng.uniform(-1, 1, (1, 3)).astype(np.float32),
                np.array([0.0]), np.array([False]), [{}])
    assert buf.observations["images"].shape == (50, IMG[1], IMG[2], IMG[0])  # stored channels-last
    batch = buf.sample(64)
    images = batch.observations["images"]
    assert images.shape == (64, *IMG) and images.is_contiguous(memory_format=th.channels_last)
    slots = batch.observations["tcp"][:, 0].long().numpy()
    plain = buf._get_samples(slots)
    assert th.equal(plain.observations["tcp"], batch.observations["tcp"])
    obs_shifts = _assert_edge_replicated_shifts(plain.observations["images"], images, 2)
    next_shifts = _assert_edge_replicated_shifts(plain.next_observations["images"], batch.next_observations["images"], 2)
    assert len(obs_shifts) > 10 and len(next_shifts) > 10
    assert not th.equal(images, plain.observations["images"])
    unshifted = CompactDictReplayBuffer(50, space, spaces.Box(-1, 1, (3,), np.float32), device="cpu", seed=0)
    unshifted.__dict__.update({k: v for k, v in buf.__dict__.items() if k in ("observations", "has_transition",
                                                                              "pos", "full", "_next_pending")})
    assert th.equal(unshifted._get_samples(slots).observations["images"], plain.observations["images"])


def test_buffer_pickled_before_channels_last_storage_still_loads():
    space = PointReachEnv().observation_space
    buf = CompactDictReplayBuffer(5, space, spaces.Box(-1, 1, (3,), np.float32), device="cpu", seed=0)
    for tag in range(3):
        buf.add(_tagged_obs(space, 10 * tag), _tagged_obs(space, 10 * tag + 10), np.zeros((1, 3), np.float32),
                np.array([0.0]), np.array([False]), [{}])
    buf.observations["images"][1, 3, 4, 5] = 77  # slot 1, row 3, column 4, channel 5
    expected = buf._get_samples(np.array([0, 1])).observations["images"].clone()
    old = pickle.loads(pickle.dumps(buf))
    old.observations["images"] = np.ascontiguousarray(old.observations["images"].transpose(0, 3, 1, 2))
    state = dict(old.__dict__)
    del state["image_keys"], state["augment_pad"]
    restored = CompactDictReplayBuffer.__new__(CompactDictReplayBuffer)
    restored.__setstate__(state)
    assert restored.augment_pad == 0
    assert th.equal(restored._get_samples(np.array([0, 1])).observations["images"], expected)
    assert int(expected[1, 5, 3, 4]) == 77


def test_bf16_bits_of_every_uint8_value_are_torchs_bf16_and_round_trip():
    from dqpipe.learn.buffer import bf16_bits_to_uint8, uint8_to_bf16_bits

    values = np.arange(256, dtype=np.uint8)
    bits = uint8_to_bf16_bits(values)
    assert np.array_equal(th.from_numpy(bits).view(th.bfloat16).float().numpy(), values.astype(np.float32))
    assert np.array_equal(bits, th.from_numpy(values).to(th.bfloat16).view(th.int16).numpy().view(np.uint16))
    assert np.array_equal(bf16_bits_to_uint8(bits), values)


def test_bf16_image_storage_samples_the_same_values_and_pickles_uint8():
    space = PointReachEnv().observation_space
    action_space = spaces.Box(-1, 1, (3,), np.float32)
    buffers = [CompactDictReplayBuffer(40, space, action_space, device="cpu", seed=3, augment_pad=2, bf16_images=b)
               for b in (False, True)]
    rng = np.random.default_rng(0)
    for k in range(60):  # wraps around the ring
        obs = {"images": rng.integers(0, 256, (1, *IMG), dtype=np.uint8), "tcp": np.full((1, 7), k, np.float32),
               "target": np.zeros((1, 7), np.float32)}
        nxt = {**obs, "images": rng.integers(0, 256, (1, *IMG), dtype=np.uint8)}
        for buf in buffers:
            buf.add(obs, nxt, np.zeros((1, 3), np.float32), np.array([0.0]), np.array([k % 9 == 8]), [{}])
    plain, bf16 = buffers
    assert bf16.nbytes() - plain.nbytes() == plain.observations["images"].nbytes  # twice the image bytes
    assert bf16.nbytes() == CompactDictReplayBuffer.estimate_nbytes(space, action_space, 40, bf16_images=True)
    a, b = plain.sample(32), bf16.sample(32)
    for key in ("observations", "next_observations"):
        images = getattr(b, key)["images"]
        assert images.dtype == th.bfloat16 and images.is_contiguous(memory_format=th.channels_last)
        assert th.equal(images.float(), getattr(a, key)["images"].float())
    restored = pickle.loads(pickle.dumps(bf16))
    assert restored.observations["images"].dtype == np.uint8 and not restored.bf16_images  # pickles stay uint8
    assert np.array_equal(restored.observations["images"], plain.observations["images"])
    restored.store_images_as_bf16(True)
    assert th.equal(restored.sample(32).observations["images"].float(), plain.sample(32).observations["images"].float())


def test_bf16_buffer_images_give_the_same_updates():
    """The speed-up is exact: the encoder sees the same bf16 values whether the buffer or the encoder converts."""
    from dqpipe.learn.policy import bf16_supported

    if not bf16_supported("cpu"):
        pytest.skip("this CPU has no native bf16: the buffer keeps uint8")

    def run(bf16_images: bool | None) -> tuple[bool, dict[str, th.Tensor]]:
        sac = dataclasses.replace(load_params(ROOT / "params.yaml").sac, **SMALL_SAC)
        model = make_agent(PointReachEnv(), sac, 5, buffer_bf16_images=bf16_images)
        model.learn(80)
        return model.replay_buffer.bf16_images, model.policy.state_dict()

    stored_bf16, with_bf16 = run(None)  # automatic: bf16 here
    stored_uint8, without = run(False)
    assert stored_bf16 and not stored_uint8
    for key in with_bf16:
        assert th.equal(with_bf16[key], without[key]), key


# -- agent ------------------------------------------------------------------------------------------


def test_learn_runs_and_updates_encoder_actor_and_critic():
    model = _agent(PointReachEnv())
    assert model._buffer_shift_pad() == 0 and model.replay_buffer.augment_pad == 4  # the buffer shifts
    assert _agent(PointReachEnv(), augment=False).replay_buffer.augment_pad == 0
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.learn(300)
    assert model._n_updates == 300 - 40
    after = model.policy.state_dict()
    for prefix in ["encoder.", "actor.", "critic.", "critic_target."]:
        assert any(not th.equal(before[k], after[k]) for k in after if k.startswith(prefix)), prefix


def test_actor_loss_does_not_reach_the_encoder():
    model = _agent(PointReachEnv(), learning_starts=1000)
    model.learn(60)
    data = model.replay_buffer.sample(16)
    features, _ = model._encode_batch(data.observations["images"], data.next_observations["images"])
    model.policy.zero_grad(set_to_none=True)
    loss, _ = model.actor_loss(features, data.observations, th.tensor(0.1))
    loss.backward()
    assert all(p.grad is None for p in model.policy.encoder.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.actor.parameters())
    # ... while the critic loss does train it
    q = model.critic(model.policy.critic_input(features, data.observations), data.actions)
    sum(x.pow(2).mean() for x in q).backward()
    assert all(p.grad is not None for p in model.policy.encoder.parameters())


def test_asymmetric_critic_sees_target_and_actor_does_not():
    model = _agent(PointReachEnv(), learning_starts=1000)
    assert model.policy.actor_keys == ["tcp"] and model.policy.critic_keys == ["tcp", "target"]
    symmetric = _agent(PointReachEnv(), learning_starts=1000, asymmetric=False)
    assert symmetric.policy.critic_keys == ["tcp"]
    no_target = _agent(PointReachEnv(with_target=False), learning_starts=1000)
    assert no_target.policy.critic_keys == ["tcp"]


def test_predict_deterministic_is_repeatable_and_is_the_mean():
    env = PointReachEnv()
    model = _agent(env)
    model.learn(60)
    obs, _ = env.reset(seed=3)
    a1, _ = model.predict(obs, deterministic=True)
    a2, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    assert a1.shape == (3,) and np.all(np.abs(a1) <= 1)
    stochastic = {tuple(model.predict(obs, deterministic=False)[0]) for _ in range(5)}
    assert len(stochastic) > 1


@pytest.mark.parametrize("encoder", [{}, {"encoder_pool": "keypoints", "encoder_channels": 12}], ids=["flatten", "keypoints"])
def test_save_load_round_trip_and_continue_learning(tmp_path, encoder):
    env = PointReachEnv(image_shape=(6, 48, 48) if encoder else IMG)  # keypoints need maps of several positions
    model = _agent(env, **encoder)
    model.learn(120)
    obs, _ = env.reset(seed=5)
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "replay.pkl")

    loaded = ImageSAC.load(tmp_path / "model.zip", env=env, device="cpu")
    assert isinstance(loaded.policy, SharedEncoderSACPolicy)
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, loaded.policy.state_dict()[key]), key
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], action)
    loaded.load_replay_buffer(tmp_path / "replay.pkl")
    assert isinstance(loaded.replay_buffer, CompactDictReplayBuffer)
    n_before = loaded.replay_buffer.n_transitions()
    n_updates = loaded._n_updates
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded._n_updates == n_updates + 60
    assert loaded.replay_buffer.n_transitions() > n_before


def test_seeded_cpu_runs_give_identical_weights():
    def run() -> dict[str, th.Tensor]:
        model = _agent(PointReachEnv(), seed=7)
        model.learn(100)
        return model.policy.state_dict()

    first, second = run(), run()
    for key in first:
        assert th.equal(first[key], second[key]), key


@pytest.mark.slow
def test_aux_head_learns_to_locate_the_target_and_feeds_the_actor():
    """The images of PointReachEnv encode the target's x: the aux loss reaches the encoder, and trained with
    it the estimate of the target-minus-TCP error is far better than without it (weight 0). The head estimates
    the target and the TCP is subtracted, so the x of target − TCP is predictable although the images hold only
    the target's x."""
    losses, x_residual = {}, {}
    for weight in (0.0, 1.0):
        env = PointReachEnv()
        model = _agent(env, encoder="aux", aux_weight=weight, learning_starts=40)
        model.learn(400)
        data = model.replay_buffer.sample(128)
        with th.no_grad():
            obs = data.observations
            losses[weight] = model.policy.aux_loss(model.policy.encode(obs["images"]), obs).item()
            estimate = model.policy.aux_estimate(model.policy.encode(obs["images"]), obs)[:, 0]
            truth = model.policy.target_error(obs)[:, 0]
            x_residual[weight] = (th.mean((estimate - truth) ** 2) / th.var(truth)).item()
    # Only x is in the images (the target's other coordinates are not), so the whole loss falls by little and by
    # machine (fp32: 0.63-0.81 of the untrained head's over seeds 0-2; it once had to be below 0.8, which bf16
    # met and fp32 missed at 0.81): the x of target − TCP is the measure. From the image features alone the TCP's x
    # (half of target − TCP's variance) could not be predicted; fp32, seeds 0-2: 0.06-0.10 against 0.36-0.54.
    assert losses[1.0] < losses[0.0], losses
    assert x_residual[1.0] < 0.25 and x_residual[1.0] < 0.5 * x_residual[0.0], x_residual
    policy = model.policy
    assert policy.aux_head is not None and policy.aux_head.out_features == 7
    assert policy.actor.latent_pi[0].in_features == policy.features_dim + 7 + 7  # features, tcp, the estimate
    policy.zero_grad(set_to_none=True)
    policy.aux_loss(policy.encode(data.observations["images"]), data.observations).backward()
    assert all(p.grad is not None for p in policy.encoder.parameters())
    obs = {k: th.as_tensor(v[None]) for k, v in env.reset(seed=1)[0].items()}
    features = policy.encode(obs["images"])
    th.testing.assert_close(policy.actor_input(features, obs)[:, -7:], policy.aux_estimate(features, obs))
    assert policy.aux_head.in_features == policy.features_dim


def _yaw_poses(position: th.Tensor, yaw: th.Tensor) -> th.Tensor:
    """(N, 9) pose features: ``position`` (N, 3) and the first two rotation columns of a tool pointing down
    (z axis along −z of the base) turned by ``yaw`` (N,) about the vertical."""
    c, s, zero = th.cos(yaw), th.sin(yaw), th.zeros_like(yaw)
    return th.cat([position, th.stack([c, s, zero], 1), th.stack([s, -c, zero], 1)], dim=1)


def _random_rotation_poses(values: list[float]) -> th.Tensor:
    """A (N, 9) batch of proper poses from 7 floats each: position, then a (unnormalised) quaternion."""
    v = th.tensor(values, dtype=th.float64).reshape(-1, 7)
    q = v[:, 3:] / v[:, 3:].norm(dim=1, keepdim=True).clamp_min(1e-6)
    w, x, y, z = q.unbind(1)
    col0 = th.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], 1)
    col1 = th.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], 1)
    return th.cat([v[:, :3], col0, col1], dim=1)


_floats = st.floats(-2.0, 2.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(_floats, min_size=14, max_size=14).filter(
    lambda v: min(sum(x * x for x in v[3:7]), sum(x * x for x in v[10:14])) > 0.05))  # quaternions with a direction
def test_pose_in_frame_and_back_is_the_identity_and_composes_rotations(values):
    pose, frame = _random_rotation_poses(values).unbind(0)
    pose, frame = pose[None], frame[None]
    relative = pose_in_frame(pose, frame)
    th.testing.assert_close(pose_from_frame(relative, frame), pose)

    def rotation(p: th.Tensor) -> th.Tensor:
        return th.stack([p[0, 3:6], p[0, 6:9], th.linalg.cross(p[0, 3:6], p[0, 6:9])], 1)

    th.testing.assert_close(rotation(relative), rotation(frame).T @ rotation(pose))  # R_rel = R_fᵀ R
    th.testing.assert_close(relative[0, :3], rotation(frame).T @ (pose[0, :3] - frame[0, :3]))
    identity = pose_in_frame(frame, frame)[0]
    th.testing.assert_close(identity, th.tensor([0, 0, 0, 1, 0, 0, 0, 1, 0], dtype=th.float64))


def test_aux_head_in_the_tcp_frame_learns_a_yaw_seen_relative_to_the_tool():
    """Images that show only the target's yaw relative to the TCP (as the wrist camera does) and a TCP at any
    yaw: estimated in the TCP frame and composed with the TCP pose, the target's rotation is learned; in
    the base frame it cannot be (the features do not hold the TCP's yaw): its error stays above the variance."""
    space = spaces.Dict({"images": spaces.Box(0, 255, IMG, np.uint8),
                         "tcp": spaces.Box(-np.inf, np.inf, (9,), np.float32),
                         "target": spaces.Box(-np.inf, np.inf, (9,), np.float32)})
    generator = th.Generator().manual_seed(0)

    def batch(n: int) -> dict[str, th.Tensor]:
        tcp_yaw, relative_yaw = (th.rand(n, generator=generator) * 2 - 1) * th.pi, th.rand(n, generator=generator) - 0.5
        position = th.tensor([0.0, -0.5, 0.3]).expand(n, 3)
        images = th.randint(0, 40, (n, *IMG), generator=generator, dtype=th.uint8)
        images[:, :, :12] += (100 + 80 * th.cos(4 * relative_yaw)).to(th.uint8)[:, None, None, None]
        images[:, :, 12:] += (100 + 80 * th.sin(4 * relative_yaw)).to(th.uint8)[:, None, None, None]
        return {"images": images, "tcp": _yaw_poses(position, tcp_yaw),
                "target": _yaw_poses(position, tcp_yaw + relative_yaw)}

    residual = {}
    for frame in ("base", "tcp"):
        th.manual_seed(0)
        policy = SharedEncoderSACPolicy(space, spaces.Box(-1, 1, (3,), np.float32), lambda _: 1e-3,
                                        features_dim=16, aux_target=True, aux_frame=frame)
        for _ in range(300):
            obs = batch(64)
            loss = policy.aux_loss(policy.encode(obs["images"]), obs)
            policy.critic.optimizer.zero_grad()
            loss.backward()
            policy.critic.optimizer.step()
        obs = batch(256)
        with th.no_grad():
            error = policy.aux_estimate(policy.encode(obs["images"]), obs) - policy.target_error(obs)
        truth = policy.target_error(obs)
        residual[frame] = (error[:, 3:].pow(2).sum() / (truth[:, 3:] - truth[:, 3:].mean(0)).pow(2).sum()).item()
    assert residual["tcp"] < 0.2 and residual["base"] > 0.8, residual


def test_aux_frame_tcp_needs_nine_d_poses():
    with pytest.raises(ValueError, match="9-D poses"):
        SharedEncoderSACPolicy(PointReachEnv().observation_space, spaces.Box(-1, 1, (3,), np.float32),
                               lambda _: 1e-3, aux_target=True, aux_frame="tcp")


def test_aux_only_encoder_learns_from_the_aux_head_alone():
    """sac.encoder aux_only: the critic's loss stops at the features, so with the aux head's weight at 0 the
    encoder never moves (with aux it does), while the Q heads and the aux head still learn."""
    moved = {}
    for encoder in ("aux", "aux_only"):
        model = _agent(PointReachEnv(), encoder=encoder, aux_weight=0.0, learning_starts=40)
        before = {k: v.clone() for k, v in model.policy.state_dict().items()}
        model.learn(60)
        after = model.policy.state_dict()
        changed = {k for k in before if not th.equal(before[k], after[k])}
        moved[encoder] = {k.split(".")[0] for k in changed}
    assert "encoder" in moved["aux"] and "encoder" not in moved["aux_only"]
    assert {"critic", "actor"} <= moved["aux_only"]
    model = _agent(PointReachEnv(), encoder="aux_only", aux_weight=1.0, learning_starts=40)
    before = {k: v.clone() for k, v in model.policy.encoder.state_dict().items()}
    model.learn(60)
    assert any(not th.equal(before[k], v) for k, v in model.policy.encoder.state_dict().items())  # the aux loss


@pytest.mark.parametrize("encoder", ["aux", "aux_only"])
def test_with_snapshots_the_aux_head_learns_from_them_and_not_from_the_replay_batch(encoder, tmp_path):
    """sac.aux_snapshots: the aux loss is computed on posed-scene frames. Their targets sit at 5 m, the replay
    buffer's within 1 m: the head's running target mean follows the snapshots. Not saved with the model."""
    from dqpipe.learn.snapshots import SnapshotSet

    count = 64
    generator = th.Generator().manual_seed(0)
    target = th.tensor([5.0, 5.0, 5.0, 0.0, 0.0, 0.0, 1.0]).repeat(count, 1)
    tcp = th.cat([th.rand(count, 3, generator=generator), target[:, 3:]], dim=1)
    images = th.randint(0, 255, (count, *IMG), generator=generator, dtype=th.uint8)
    snapshots = SnapshotSet(images, tcp, target, np.zeros(count, dtype=int))
    model = _agent(PointReachEnv(), encoder=encoder, learning_starts=40)
    model.aux_snapshots = snapshots
    before = {k: v.clone() for k, v in model.policy.encoder.state_dict().items()}
    model.learn(60)
    position_mean = model.policy.aux_target_mean[:3] / 10.0  # decimetres
    assert th.allclose(position_mean, th.full((3,), 5.0), atol=0.01), position_mean
    assert any(not th.equal(before[k], v) for k, v in model.policy.encoder.state_dict().items())
    model.save(tmp_path / "model.zip")
    assert ImageSAC.load(tmp_path / "model.zip", device="cpu").aux_snapshots is None


def test_state_check_gives_the_actor_the_true_target_relative_to_the_tcp():
    env = PointReachEnv()
    model = _agent(env, encoder="state", learning_starts=1000)
    obs = {k: th.as_tensor(v[None]) for k, v in env.reset(seed=2)[0].items()}
    features = model.policy.encode(obs["images"])
    error = model.policy.actor_input(features, obs)[:, -7:]
    expected = obs["target"] - obs["tcp"]
    expected[:, :3] *= 10.0
    th.testing.assert_close(error, expected)


def test_oracle_warmup_fills_the_buffer_with_noisy_demonstrations():
    env = PointReachEnv()
    model = _agent(env, warmup="oracle", warmup_noise=0.1, learning_starts=200)
    model.learn(200)
    buffer = model.replay_buffer
    starts = buffer.has_transition  # the slots where a transition (observation, action) starts
    tcp, target = buffer.observations["tcp"][starts, :3], buffer.observations["target"][starts, :3]
    oracle = np.clip((target - tcp) / env.step_m, -1, 1)
    residual = buffer.actions[starts] - oracle
    saturated = np.abs(oracle) > 0.8  # clipping to [-1, 1] biases the noise there
    assert abs(residual[~saturated].mean()) < 0.03 and 0.07 < residual[~saturated].std() < 0.13


# -- overlapped collection and updates ------------------------------------------------------------------


def _policy_parameters(module) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_overlapped_updates_are_deterministic_and_lose_no_transition():
    runs = []
    for _ in range(2):
        model = _agent(PointReachEnv(), overlap=True, train_freq=3)
        model.learn(150)
        runs.append(model)
    synchronous = _agent(PointReachEnv(), overlap=False, train_freq=3)
    synchronous.learn(150)
    for model in runs:
        assert model._background is None  # learn() ends synchronized
        assert model.replay_buffer.has_transition.sum() == 150
        assert model._n_updates == synchronous._n_updates > 30
    first, second = (_policy_parameters(m.policy) for m in runs)
    for key in first:
        assert th.equal(first[key], second[key]), key
    np.testing.assert_array_equal(runs[0].replay_buffer.actions, runs[1].replay_buffer.actions)


def test_the_overlapped_rollout_acts_with_the_policy_from_before_the_updates():
    model = _agent(PointReachEnv(), overlap=True)
    model.learn(60)  # past learning_starts
    before = _policy_parameters(model.policy)
    model.train(gradient_steps=3, batch_size=16)  # runs in the background
    background = model._background
    assert background is not None
    model.synchronize()
    behaviour = _policy_parameters(background.behaviour)
    after = _policy_parameters(model.policy)
    assert all(th.equal(before[k], behaviour[k]) for k in before)
    assert any(not th.equal(before[k], after[k]) for k in before)


def test_overlap_differs_from_the_synchronous_run_only_once_updates_start():
    overlapped, synchronous = (_agent(PointReachEnv(), overlap=flag, train_freq=3) for flag in (True, False))
    overlapped.learn(120), synchronous.learn(120)
    actions = overlapped.replay_buffer.actions, synchronous.replay_buffer.actions
    np.testing.assert_array_equal(actions[0][:40], actions[1][:40])  # the random warm-up
    assert not np.array_equal(actions[0][46:120], actions[1][46:120])  # one rollout of lag, its own noise


def test_a_saved_overlapped_model_holds_no_copy_of_its_behaviour_snapshot(tmp_path):
    import zipfile

    model = _agent(PointReachEnv(), overlap=True, train_freq=3)
    model.learn(60)
    assert model._behaviour_policy is not None
    model.save(tmp_path / "model.zip")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        data = archive.read("data").decode()
    assert "_behaviour_policy" not in data and "_background" not in data
    ImageSAC.load(tmp_path / "model.zip", device="cpu")
