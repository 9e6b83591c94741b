"""Benchmark: V-HACD (PyBullet) vs CoACD on a few YCB scans; prints one JSON document.

Per object and method: wall time (s), hull count, volume of the union of the hulls vs the scan's
volume (relative error, and IoU, both by Monte-Carlo sampling of the bounding box), and a
Hausdorff-like surface distance (95th percentile and max of the symmetric nearest-neighbour distance
between surface samples, m). Run from the repository root, for example::

    OMP_NUM_THREADS=1 nice .venv/bin/python benchmarks/bench_decomposition.py --raw /tmp/convert/raw

The raw root holds ``{id}/google_16k/textured.obj`` (extract the mirror's archives there).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, cKDTree

from dqpipe.cli import exit_status
from dqpipe.assets.mesh import decompose, load_scan, scan_files, solid_of

DEFAULT_OBJECTS = ("061_foam_brick", "011_banana", "025_mug")
METHODS = (
    {"method": "vhacd", "vhacd_resolution": 20000},
    {"method": "vhacd", "vhacd_resolution": 100000},
    {"method": "coacd", "coacd_threshold": 0.08, "coacd_max_hulls": 32},
)


def inside_mesh(mesh: trimesh.Trimesh, points: np.ndarray, chunk: int = 200) -> np.ndarray:
    """Generalised winding number > 0.5: robust to the scans' few non-manifold edges (no rtree needed)."""
    tris = np.asarray(mesh.triangles)
    wn = np.empty(len(points))
    for s in range(0, len(points), chunk):
        a, b, c = (tris[None, :, k, :] - points[s:s + chunk, None, :] for k in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=2) for v in (a, b, c))
        det = np.einsum("ijk,ijk->ij", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ijk,ijk->ij", a, b) * lc + np.einsum("ijk,ijk->ij", b, c) * la \
            + np.einsum("ijk,ijk->ij", c, a) * lb
        wn[s:s + chunk] = np.arctan2(det, den).sum(axis=1) / (2 * np.pi)
    return wn > 0.5


def inside_hulls(equations: list[np.ndarray], points: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """(N, H) membership of each point in each hull (half-space test)."""
    return np.stack([np.all(points @ eq[:, :3].T + eq[:, 3] <= tol, axis=1) for eq in equations], axis=1)


def sample_surface(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> np.ndarray:
    return trimesh.sample.sample_surface(mesh, count, seed=rng)[0]


def measure(solid: trimesh.Trimesh, hulls: list[trimesh.Trimesh], rng: np.random.Generator, n_volume: int, n_surface: int) -> dict:
    equations = [ConvexHull(h.vertices).equations for h in hulls]
    lo, hi = solid.bounds
    pts = rng.uniform(lo, hi, size=(n_volume, 3))
    in_mesh = inside_mesh(solid, pts)
    in_hull = inside_hulls(equations, pts).any(axis=1)
    box = float(np.prod(hi - lo))
    union = box * in_hull.mean()
    # Surface of the union of the hulls: hull-surface samples not strictly inside another hull.
    areas = np.array([h.area for h in hulls])
    counts = np.maximum(1, np.round(n_surface * areas / areas.sum()).astype(int))
    hull_pts = []
    for k, (h, n) in enumerate(zip(hulls, counts)):
        s = sample_surface(h, int(n), rng)
        others = [eq for j, eq in enumerate(equations) if j != k]
        if others:
            s = s[~inside_hulls(others, s, tol=1e-4).any(axis=1)]  # on or in a neighbour: not the union surface
        hull_pts.append(s)
    hull_pts = np.vstack(hull_pts)
    mesh_pts = sample_surface(solid, n_surface, rng)
    d = np.concatenate([cKDTree(mesh_pts).query(hull_pts)[0], cKDTree(hull_pts).query(mesh_pts)[0]])
    return {
        "hulls": len(hulls),
        "volume_error_rel": float((union - solid.volume) / solid.volume),
        "iou": float((in_mesh & in_hull).sum() / max(1, (in_mesh | in_hull).sum())),
        "surface_distance_p95_m": float(np.percentile(d, 95)),
        "surface_distance_max_m": float(d.max()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--raw", type=Path, default=Path("data/ycb/raw"), help="raw root holding {id}/google_16k")
    parser.add_argument("--objects", nargs="*", default=list(DEFAULT_OBJECTS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--volume-samples", type=int, default=3000)
    parser.add_argument("--surface-samples", type=int, default=20000)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    results = []
    for object_id in args.objects:
        solid = solid_of(load_scan(scan_files(args.raw, object_id)))
        for config in METHODS:
            kwargs = {k: v for k, v in config.items() if k != "method"}
            kwargs.setdefault("vhacd_resolution", 100000)
            start = time.perf_counter()
            hulls = decompose(solid, config["method"], **kwargs)
            seconds = time.perf_counter() - start
            row = {"object": object_id, **config, "seconds": round(seconds, 3)}
            row.update(measure(solid, hulls, rng, args.volume_samples, args.surface_samples))
            results.append(row)
            print(json.dumps(row), flush=True, file=sys.stderr)  # progress
    print(json.dumps({"benchmark": "decomposition", "results": results}, indent=2))


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
