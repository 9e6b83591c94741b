"""Evaluation videos: trained agents side by side on the same fixed evaluation episodes, as animated GIFs.

    python -m dqpipe.video --model dq=models/finetune/best_model.zip --model euler=<other run>/best_model.zip \
        [--episodes 3] [--resolution 320] [--out reports/videos]

One GIF per episode (the first ``--episodes`` of the evaluate stage's fixed list, ``evaluate.episode_seed``,
training objects), one row per model: the front camera and the wrist camera in colour at ``--resolution``
pixels, with the step and the TCP-to-target error (position mm, angle rad) written on every frame. Each agent
acts exactly as in evaluation (deterministic, on its own 84 px grey and depth observation); the colour views
are rendered beside it for the reader and never reach the policy. A file over ``--max-mib`` is re-encoded
with every other frame (then smaller images) until it fits, so that it can be committed.
"""

from __future__ import annotations

import argparse
import io
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dqpipe.cli import exit_status
from dqpipe.config import Params, load_params
from dqpipe.errors import ConfigError
from dqpipe.io import write_bytes_atomic
from dqpipe.task import EpisodeSpec

VIEWS = ("front", "wrist")
FRAME_SECONDS = 0.1  # the env's control period: the GIF plays in real time


def _caption(image: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    from PIL import Image, ImageDraw

    picture = Image.fromarray(image)
    draw = ImageDraw.Draw(picture)
    for row, text in enumerate(lines):
        x, y = 4, 4 + 12 * row
        draw.text((x + 1, y + 1), text, fill=(0, 0, 0))
        draw.text((x, y), text, fill=(255, 255, 255))
    return np.asarray(picture)


def episode_frames(env, model, spec: EpisodeSpec, label: str, resolution: int) -> list[np.ndarray]:
    """Run ``model`` deterministically on ``spec``; one captioned (front | wrist) frame per step, reset included."""
    observation, info = env.reset(seed=spec.reset_seed, options={"episode": spec})
    rig = env.unwrapped.robot.cameras
    frames, step, done = [], 0, False
    while True:
        views = np.concatenate([rig.render_rgb(view, resolution) for view in VIEWS], axis=1)
        frames.append(_caption(views, [
            f"{label}  {spec.object_id}  step {step}/{env.unwrapped.cfg.max_steps}",
            f"error {info['linear_error_m'] * 1000:.0f} mm / {info['angle_error_rad']:.2f} rad",
        ]))
        if done:
            return frames
        action, _ = model.predict(observation, deterministic=True)
        observation, _, terminated, truncated, info = env.step(action)
        step += 1
        done = terminated or truncated


def write_gif(frames: Sequence[np.ndarray], path: Path, max_bytes: int) -> dict:
    """Write an animated GIF atomically; halve the frame rate, then the size, until it is under ``max_bytes``."""
    from PIL import Image

    keep, scale = 1, 1.0
    while True:
        chosen = list(frames[::keep])
        if chosen[-1] is not frames[-1]:
            chosen.append(frames[-1])  # always show the final pose
        images = [Image.fromarray(f) for f in chosen]
        if scale < 1.0:
            size = (int(images[0].width * scale), int(images[0].height * scale))
            images = [im.resize(size, Image.Resampling.BILINEAR) for im in images]
        # In memory, then written whole (regression: a fixed <name>.gif.tmp beside it, left by an error or a kill).
        buffer = io.BytesIO()
        images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], optimize=True, loop=0,
                       duration=int(1000 * FRAME_SECONDS * keep))
        size_bytes = buffer.getbuffer().nbytes
        if size_bytes <= max_bytes or (keep >= 4 and scale <= 0.25):
            write_bytes_atomic(path, buffer.getvalue())
            return {"path": str(path), "bytes": size_bytes, "frames": len(images), "frame_step": keep,
                    "scale": scale, "width": images[0].width, "height": images[0].height}
        if keep < 4:
            keep *= 2
        else:
            scale /= 2


def render_videos(params: Params, models: dict[str, Path], out_dir: Path, *, scene_dir: Path, objects_manifest: Path,
                  episodes: int = 3, resolution: int = 320, max_bytes: int = 2 * 1024 * 1024) -> list[dict]:
    """One GIF per episode under ``out_dir``, the models stacked in the order given; returns what was written."""
    from dqpipe.env import ReachEnv
    from dqpipe.evaluate import evaluation_episodes
    from dqpipe.learn.agent import load_agent

    if not models:
        raise ConfigError("no model given: pass --model LABEL=PATH (once per agent to compare)")
    loaded = {}
    for label, path in models.items():
        if not Path(path).exists():
            raise ConfigError(f"model {path} not found: run `dvc repro finetune` (or give another --model {label}=PATH)")
        loaded[label] = load_agent(path, params.scene.camera_resolution)
    specs = evaluation_episodes(params, params.objects.train)[:episodes]
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    envs = {}
    try:
        for label, model in loaded.items():
            privileged = "target" in model.observation_space.spaces
            envs[label] = ReachEnv(params=params, object_ids=params.objects.train, scene_dir=scene_dir,
                                   objects_manifest=objects_manifest, privileged=privileged)
        for index, spec in enumerate(specs):
            rows = [episode_frames(envs[label], model, spec, label, resolution) for label, model in loaded.items()]
            length = max(len(r) for r in rows)
            rows = [r + [r[-1]] * (length - len(r)) for r in rows]
            frames = [np.concatenate(step, axis=0) for step in zip(*rows)]
            name = f"episode{index}_{spec.object_id}_{'_vs_'.join(loaded)}.gif"
            written.append({"episode": index, "object_id": spec.object_id,
                            **write_gif(frames, out_dir / name, max_bytes)})
    finally:
        for env in envs.values():
            env.close()
    return written


def _parse_models(values: Sequence[str]) -> dict[str, Path]:
    models = {}
    for value in values:
        label, sep, path = value.partition("=")
        if not sep or not label or not path:
            raise ConfigError(f"--model {value!r} must be LABEL=PATH, e.g. dq=models/finetune/best_model.zip")
        if label in models:
            raise ConfigError(f"--model label {label!r} is given twice: use one label per model")
        models[label] = Path(path)
    return models


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", action="append", default=[], metavar="LABEL=PATH", help="an agent (repeat to compare)")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--scene-dir", type=Path, default=Path("data/scene"))
    parser.add_argument("--objects-manifest", type=Path, default=Path("data/ycb/objects.json"))
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--resolution", type=int, default=320, help="pixels of each colour view")
    parser.add_argument("--max-mib", type=float, default=2.0, help="largest file size, MiB")
    parser.add_argument("--out", type=Path, default=Path("reports/videos"))
    args = parser.parse_args(argv)

    def run() -> None:
        if args.episodes < 1 or args.resolution < 16:
            raise ConfigError("--episodes must be >= 1 and --resolution >= 16")
        if args.out.exists() and not args.out.is_dir():  # was a FileExistsError traceback, after loading the models
            raise ConfigError(f"--out {args.out} is a file: give a folder for the GIFs")
        models = _parse_models(args.model)
        written = render_videos(load_params(args.params), models, args.out,
                                scene_dir=args.scene_dir, objects_manifest=args.objects_manifest,
                                episodes=args.episodes, resolution=args.resolution,
                                max_bytes=int(args.max_mib * 1024 * 1024))
        for item in written:
            print(f"{item['path']}: {item['bytes'] / 1024:.0f} KiB, {item['frames']} frames, {item['width']}x{item['height']}")

    return exit_status(run)


if __name__ == "__main__":
    sys.exit(main())
