"""Dead and dormant encoder filters: counted on known weights, and measured for a real agent in the real scene."""

import json

import pytest
import torch as th
from hypothesis import given, settings
from hypothesis import strategies as st

from dqpipe.env import ReachEnv
from dqpipe.learn.agent import make_agent
from dqpipe.learn.dormant import conv_activity, fresh_encoder, main, measure
from dqpipe.learn.encoder import ImageEncoder


def _images(count=16, channels=6, size=32, seed=0):
    generator = th.Generator().manual_seed(seed)
    return th.randint(0, 256, (count, channels, size, size), dtype=th.uint8, generator=generator)


def test_a_filter_that_is_never_positive_is_dead_and_a_faint_one_only_dormant():
    th.manual_seed(0)
    encoder = ImageEncoder((6, 32, 32), channels=8, strides=(2, 1), kernel_sizes=3)
    first = encoder.convs[0]
    with th.no_grad():
        first.weight[:] = first.weight.abs()  # every filter fires on non-negative pixels
        first.bias.zero_()
        first.weight[3] = -first.weight[3].abs()  # never positive on non-negative pixels: dead
        first.weight[5] *= 1e-4  # alive, but far below the layer's mean activity
    layers = conv_activity(encoder, _images(), tau=0.025)
    assert [layer.conv for layer in layers] == [0, 1]
    assert layers[0].filters == 8 and layers[0].dead == 1 and layers[0].dormant == 2
    assert conv_activity(encoder, _images(), tau=0.0)[0].dormant == 1  # tau 0: dormant is dead


def test_the_keypoint_encoders_last_conv_has_no_relu_and_is_not_scored():
    encoder = ImageEncoder((6, 32, 32), channels=6, strides=(2, 1), kernel_sizes=3, pool="keypoints", image_groups=3)
    assert [layer.conv for layer in conv_activity(encoder, _images())] == [0]


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**16), tau=st.floats(0.0, 0.5))
def test_dead_filters_are_among_the_dormant_ones(seed, tau):
    th.manual_seed(seed)
    encoder = ImageEncoder((6, 24, 24), channels=8, strides=(2, 1), kernel_sizes=3)
    for layer in conv_activity(encoder, _images(count=4, size=24, seed=seed), tau=tau):
        assert 0 <= layer.dead <= layer.dormant <= layer.filters


@pytest.fixture(scope="module")
def saved_model(short_episode_params, scene_assets, tmp_path_factory):
    env = ReachEnv(params=short_episode_params, object_ids=short_episode_params.objects.train,
                   scene_dir=scene_assets.scene_dir, objects_manifest=scene_assets.objects_manifest, privileged=True)
    model = make_agent(env, short_episode_params.sac, 7)
    env.close()
    with th.no_grad():  # a "trained" encoder with two filters known dead
        model.policy.encoder.convs[0].weight[:2] = -model.policy.encoder.convs[0].weight[:2].abs()
        model.policy.encoder.convs[0].bias[:2] = -1.0
    path = tmp_path_factory.mktemp("dormant") / "agent.zip"
    model.save(path)
    return path


def test_the_agents_frames_go_through_its_encoder_and_a_fresh_one(short_episode_params, scene_assets, saved_model):
    state = th.random.get_rng_state()
    [result] = measure(short_episode_params, [saved_model], scene_dir=scene_assets.scene_dir,
                       objects_manifest=scene_assets.objects_manifest, episodes=2)
    assert th.equal(th.random.get_rng_state(), state)  # the fresh encoder's seeding leaves the caller's stream alone
    assert result["frames"] == 2 * short_episode_params.env.max_steps  # every observation acted on, the resets among them
    assert result["trained"][0]["dead"] >= 2 and result["fresh"][0]["filters"] == result["trained"][0]["filters"]
    assert len(result["trained"]) == len(result["fresh"]) == 3


def test_the_fresh_encoder_is_the_models_shape_and_repeats_with_its_seed(short_episode_params, saved_model):
    from dqpipe.learn.agent import ImageSAC

    policy = ImageSAC.load(str(saved_model), device="cpu").policy
    first, again, other = fresh_encoder(policy, 1), fresh_encoder(policy, 1), fresh_encoder(policy, 2)
    assert [p.shape for p in first.parameters()] == [p.shape for p in policy.encoder.parameters()]
    assert all(th.equal(a, b) for a, b in zip(first.parameters(), again.parameters()))
    assert not th.equal(first.convs[0].weight, other.convs[0].weight)


def test_the_command_prints_each_layer_and_writes_the_json(short_episode_params, scene_assets, saved_model, tmp_path,
                                                           capsys, monkeypatch):
    monkeypatch.setattr("dqpipe.learn.dormant.load_params", lambda _path: short_episode_params)
    out = tmp_path / "dormant.json"
    assert main([str(saved_model), "--scene-dir", str(scene_assets.scene_dir), "--objects-manifest",
                 str(scene_assets.objects_manifest), "--episodes", "1", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "(4 frames of 1 episode)" in printed and "trained conv 0:" in printed and "fresh (seed" in printed
    assert json.loads(out.read_text())[0]["trained"][0]["dead"] >= 2


@pytest.mark.parametrize("argv, fix", [
    (["missing.zip"], "not found: give the path of a saved agent"),
    (["--episodes", "0"], "--episodes must be >= 1"),
    (["--tau", "1.5"], "--tau must be in [0, 1)"),
])
def test_bad_input_gets_one_line_with_the_fix(short_episode_params, saved_model, tmp_path, capsys, monkeypatch,
                                              argv, fix):
    monkeypatch.setattr("dqpipe.learn.dormant.load_params", lambda _path: short_episode_params)
    if argv[0].startswith("--"):
        argv = [str(saved_model), *argv]
    out = tmp_path / "dormant.json"
    assert main([*argv, "--json", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and fix in err[0]
    assert not out.exists()
