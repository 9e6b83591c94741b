"""Dead and dormant filters of a trained agent's image encoder, beside a fresh encoder of the same shape.

    python -m dqpipe.learn.dormant MODEL.zip [MODEL.zip ...] [--episodes 5] [--tau 0.025] [--json PATH]

A ReLU filter that is never positive, on any frame at any position, is *dead*: no gradient reaches its weights,
so training cannot revive it, and it gives the layers above nothing. Sokar et al. (2023, "The dormant neuron
phenomenon in deep reinforcement learning") score filter i of a layer as s_i = E|h_i| / mean_j E|h_j| (E over
frames and positions) and call it *dormant* where s_i <= tau (they use 0.025 and 0.1); a dead filter has s_i = 0.

The frames are the observations each agent sees on the first ``--episodes`` of the evaluate stage's fixed list
(training objects, ``evaluate.episode_seed``), acting deterministically as in evaluation. The same frames go
through a fresh encoder built from the model's own constructor parameters and seeded with ``seed``: what
training did, against what initialisation gives.

Reads the model and the scene only; writes nothing but ``--json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch as th
from torch import nn

from dqpipe.cli import exit_status
from dqpipe.config import Params, load_params
from dqpipe.errors import ConfigError
from dqpipe.io import write_text_atomic


@dataclasses.dataclass(frozen=True)
class LayerActivity:
    """The filters of one conv layer that a ReLU follows (``conv`` 0 sees the pixels)."""

    conv: int
    filters: int
    dead: int  # never positive on any frame at any position
    dormant: int  # score s_i <= tau (dead ones included)
    tau: float

    def line(self) -> str:
        return f"conv {self.conv}: {self.dead} of {self.filters} dead, {self.dormant} dormant (tau {self.tau:g})"


def conv_activity(encoder: nn.Module, images: th.Tensor, tau: float = 0.025, batch_size: int = 256) -> list[LayerActivity]:
    """The dead and dormant filters of each ReLU-followed conv of ``encoder`` (an ``ImageEncoder``) over
    ``images``, uint8 (N, C, H, W) as the encoder reads them, through its own forward pass."""
    if len(images) == 0:
        raise ConfigError("no frames to measure the encoder on: give --episodes >= 1")
    relus = [(index, layer) for index, layer in enumerate(encoder.convs) if isinstance(layer, nn.ReLU)]
    sums: dict[int, th.Tensor] = {}

    def keep(conv_index):
        def hook(_module, _inputs, output):
            total = output.detach().float().sum(dim=(0, 2, 3))  # post-ReLU: E|h| is the mean of h
            sums[conv_index] = sums.get(conv_index, 0) + total
        return hook

    # The conv a ReLU follows sits just before it in the Sequential (conv, ReLU, conv, ReLU, ...).
    handles = [layer.register_forward_hook(keep(index // 2)) for index, layer in relus]
    was_training = encoder.training
    encoder.eval()
    try:
        with th.no_grad():
            for start in range(0, len(images), batch_size):
                encoder(images[start:start + batch_size])
    finally:
        for handle in handles:
            handle.remove()
        encoder.train(was_training)
    layers = []
    for conv_index, total in sorted(sums.items()):
        # Sums, not means: the common divisor (frames x positions) cancels in the score.
        score = total / total.mean() if total.mean() > 0 else th.zeros_like(total)
        layers.append(LayerActivity(conv_index, len(total), int((total <= 0).sum()), int((score <= tau).sum()), tau))
    return layers


def fresh_encoder(policy, seed: int) -> nn.Module:
    """An untrained encoder of ``policy``'s shape: its class built again from its constructor parameters under
    ``th.manual_seed(seed)`` (the global torch generator is restored afterwards)."""
    state = th.random.get_rng_state()
    try:
        th.manual_seed(seed)
        return type(policy)(**policy._get_constructor_parameters()).encoder
    finally:
        th.random.set_rng_state(state)


def agent_frames(model, env, specs) -> th.Tensor:
    """uint8 (N, C, H, W): the images of every observation ``model`` acts on in ``specs`` (each reset's included,
    the one after an episode's last action not)."""
    from dqpipe.evaluate import agent_policy, recording, run_episode

    frames: list[np.ndarray] = []
    policy = recording(agent_policy(model), frames)
    for spec in specs:
        run_episode(env, policy, spec)
    return th.from_numpy(np.stack(frames))


def measure(params: Params, model_paths: Sequence[Path], *, scene_dir: Path, objects_manifest: Path,
            episodes: int = 5, tau: float = 0.025) -> list[dict]:
    """For each model: its frames and, on them, its encoder's layers beside a fresh encoder's (seed ``params.seed``)."""
    from dqpipe.env import ReachEnv
    from dqpipe.evaluate import evaluation_episodes
    from dqpipe.learn.agent import load_agent

    if episodes < 1:
        raise ConfigError("--episodes must be >= 1")
    if not 0 <= tau < 1:
        raise ConfigError(f"--tau must be in [0, 1), got {tau}")
    missing = [str(path) for path in model_paths if not Path(path).exists()]
    if missing:
        raise ConfigError(f"model {missing[0]} not found: give the path of a saved agent (e.g. models/finetune/best_model.zip)")
    specs = evaluation_episodes(params, params.objects.train)[:episodes]
    results = []
    for path in model_paths:
        model = load_agent(path, params.scene.camera_resolution)
        env = ReachEnv(params=params, object_ids=params.objects.train, scene_dir=scene_dir,
                       objects_manifest=objects_manifest, privileged="target" in model.observation_space.spaces)
        try:
            images = agent_frames(model, env, specs)
        finally:
            env.close()
        results.append({
            "model": str(path), "frames": len(images), "episodes": len(specs), "fresh_seed": params.seed,
            "trained": [dataclasses.asdict(a) for a in conv_activity(model.policy.encoder, images, tau)],
            "fresh": [dataclasses.asdict(a) for a in conv_activity(fresh_encoder(model.policy, params.seed), images, tau)],
        })
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dqpipe.learn.dormant", description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+", type=Path, metavar="MODEL.zip", help="saved agents")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"), help="the params the agents were trained with")
    parser.add_argument("--scene-dir", type=Path, default=Path("data/scene"))
    parser.add_argument("--objects-manifest", type=Path, default=Path("data/ycb/objects.json"))
    parser.add_argument("--episodes", type=int, default=5, help="fixed evaluation episodes whose frames are measured")
    parser.add_argument("--tau", type=float, default=0.025, help="dormancy threshold on the normalised score")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)

    def run() -> None:
        results = measure(load_params(args.params), args.models, scene_dir=args.scene_dir,
                          objects_manifest=args.objects_manifest, episodes=args.episodes, tau=args.tau)
        for result in results:
            episodes = f"{result['episodes']} episode{'s' if result['episodes'] > 1 else ''}"
            print(f"{result['model']} ({result['frames']} frames of {episodes}):")
            for trained, fresh in zip(result["trained"], result["fresh"]):
                print(f"  trained {LayerActivity(**trained).line()}; fresh (seed {result['fresh_seed']}): "
                      f"{fresh['dead']} dead, {fresh['dormant']} dormant")
        if args.json:
            write_text_atomic(args.json, json.dumps(results, indent=2) + "\n")

    return exit_status(run)


if __name__ == "__main__":
    sys.exit(main())
