"""A training stage's posed scenes (``sac.aux_snapshots``) rendered by one process and by several: wall time, and
whether the frames are the same (JSON).

Every scene's pose draws are drawn before any rendering and a scene's frames depend on nothing rendered before
them, so ``workers`` processes can render them at once (``dqpipe.learn.snapshots.collect_snapshots_in_workers``).
This renders ``--scenes`` scenes of the training objects ``--rounds`` times with 1 worker and with ``--workers``,
alternating, and reports each setting's median wall time, their ratio, and whether every round's frames, labels
and object indices were the same bytes. Run from the repository root after ``dvc repro scene``:
    python benchmarks/bench_snapshots.py [--scenes N] [--workers N] [--rounds R] [--scenes-per-chunk N] [--set KEY=VALUE ...]
"""

import argparse
import hashlib
import json
import statistics
import time
from pathlib import Path

import numpy as np

from dqpipe.cli import add_scene_options, exit_status
from dqpipe.profile import params_with

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=200, help="posed scenes per round")
    parser.add_argument("--workers", type=int, default=2, help="the other setting of workers (0: one per CPU)")
    parser.add_argument("--rounds", type=int, default=3, help="renderings per setting, alternating")
    parser.add_argument("--seed", type=int, default=0, help="the scenes' draws")
    parser.add_argument("--scenes-per-chunk", type=int, help="scenes per fresh env (default: the training's)")
    add_scene_options(parser, ROOT, "scene.camera_resolution=128")
    args = parser.parse_args()
    params = params_with(args.params, args.assignments)

    from dqpipe.learn.snapshots import SCENES_PER_CHUNK, SnapshotPoses, SnapshotScene, collect_snapshots_in_workers
    from dqpipe.task import episode_list
    from dqpipe.workers import worker_count

    object_ids = tuple(params.objects.train)
    scene = SnapshotScene(params, object_ids, args.scene_dir, args.objects_manifest)
    specs = episode_list(args.seed, args.scenes, object_ids, params.scene.spawn_center_xy_m,
                         params.scene.spawn_half_extent_m)
    poses = SnapshotPoses.from_sac(params.sac)
    per_chunk = args.scenes_per_chunk or SCENES_PER_CHUNK
    settings = {"one": 1, "several": args.workers}
    seconds: dict[str, list[float]] = {name: [] for name in settings}
    digests, frames = set(), 0
    for _ in range(args.rounds):
        for name, workers in settings.items():
            started = time.perf_counter()
            snapshots = collect_snapshots_in_workers(scene, specs, poses, np.random.default_rng(args.seed), workers,
                                                     scenes_per_chunk=per_chunk)
            seconds[name].append(round(time.perf_counter() - started, 2))
            digest = hashlib.sha256()
            for array in (snapshots.images.numpy(), snapshots.tcp.numpy(), snapshots.target.numpy(),
                          snapshots.object_index):
                digest.update(np.ascontiguousarray(array).tobytes())
            digests.add(digest.hexdigest())
            frames = len(snapshots)
    medians = {name: statistics.median(values) for name, values in seconds.items()}
    print(json.dumps({
        "scenes": args.scenes, "frames": frames, "objects": list(object_ids),
        "camera_resolution_px": params.scene.camera_resolution,
        "scenes_per_chunk": per_chunk,
        "workers": {"one": 1, "several": worker_count(args.workers, -(-args.scenes // per_chunk))},
        "seconds": seconds, "median_seconds": medians,
        "ms_per_frame_one_worker": round(1000 * medians["one"] / frames, 2),
        "speedup": round(medians["one"] / medians["several"], 3),
        "frames_identical": len(digests) == 1,
    }, indent=1))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
