"""What loading the converted YCB objects costs a process: each object's first ``loadURDF`` (PyBullet decodes its
render texture then and keeps it for the process's life), a second load of it (in a new world, as the env's next
episode does), and the process's peak memory after all of them.

Every process that builds envs pays the first loads: a training stage, each evaluation and validation worker, each
posed-scene worker. ``convert.render_texture_px`` bounds the texture they decode. Compare two conversions by their
manifests, e.g. one converted with ``--set convert.render_texture_px=0`` (the scans' own 4096 px textures).

Run from the repository root after `dvc repro convert`:
    python benchmarks/bench_object_loads.py [--objects-manifest data/ycb/objects.json]
Prints one JSON object; one process, one core.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

# PyBullet's C code prints its banner on stdout: send fd 1 to stderr so that stdout carries only the JSON.
JSON_OUT = os.fdopen(os.dup(1), "w")
sys.stdout.flush()
os.dup2(2, 1)

import pybullet as p  # noqa: E402

from dqpipe.cli import exit_status  # noqa: E402
from dqpipe.task import load_catalogue  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def timed_load(urdf: Path) -> float:
    """Milliseconds of one ``loadURDF`` of ``urdf`` into a new world, as an episode's reset does."""
    client = p.connect(p.DIRECT)
    try:
        start = time.perf_counter()
        p.loadURDF(str(urdf), flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        return (time.perf_counter() - start) * 1000
    finally:
        p.disconnect(client)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--objects-manifest", type=Path, default=ROOT / "data" / "ycb" / "objects.json")
    args = parser.parse_args()
    manifest = json.loads(args.objects_manifest.read_text()) if args.objects_manifest.is_file() else {}
    catalogue = load_catalogue(args.objects_manifest, sorted(manifest.get("objects", {})))
    first = {object_id: timed_load(info.urdf) for object_id, info in catalogue.items()}
    again = {object_id: timed_load(info.urdf) for object_id, info in catalogue.items()}
    sizes = {tuple(entry["render_texture_px"]) if entry.get("render_texture_px") else None
             for entry in manifest.get("objects", {}).values()}
    report = {
        "objects_manifest": str(args.objects_manifest),
        "objects": len(catalogue),
        # The render textures' sizes as written (width, height); null: a manifest from before they were recorded
        # (the scan's own texture), or an object that carries a mean colour instead of a texture.
        "render_texture_sizes_px": [list(size) if size else None
                                    for size in sorted(sizes, key=lambda size: (size is None, size or ()))],
        "first_load_ms": {"median": round(statistics.median(first.values()), 1),
                          "total": round(sum(first.values()), 1)},
        "second_load_ms": {"median": round(statistics.median(again.values()), 1)},
        "max_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    json.dump(report, JSON_OUT, indent=2)
    JSON_OUT.write("\n")
    JSON_OUT.flush()


if __name__ == "__main__":
    sys.exit(exit_status(main))
