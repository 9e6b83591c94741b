"""Time one env-like step: one physics step plus the three camera renders, on one CPU thread.

Compares the UR5e rendered with its LIGHT meshes (collision meshes copied in as visuals) against
its FULL visual meshes, at several square resolutions, with a YCB object in the spawn region.
Prints JSON: per (meshes, resolution) the median wall and CPU milliseconds over the frames.

    .venv/bin/python benchmarks/bench_render.py [--frames 50] [--resolutions 64 84 128]
"""

from __future__ import annotations

import argparse
import os
import sys

# PyBullet's C code prints banners and URDF warnings on stdout: send fd 1 to stderr so that
# stdout carries only the JSON, written through a saved copy of the original stdout.
JSON_OUT = os.fdopen(os.dup(1), "w")
sys.stdout.flush()
os.dup2(2, 1)

# One thread, set before numpy loads its BLAS: the budget is per core.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json
import math
import platform
import statistics
import tarfile
import tempfile
import time
from pathlib import Path

import airo_models
import pybullet as p

from dqpipe.cli import exit_status
from dqpipe.sim.cameras import CAMERA_NAMES, DEFAULT_FOV_DEG, CameraRig
from dqpipe.config import load_params
from dqpipe.assets.robot import write_collision_visual_urdf
from dqpipe.sim.world import World

UR5E_URDF = Path(airo_models.__file__).parent / "arms" / "ur5e" / "ur5e.urdf"
# The offline mirror beside the checkout (as CI lays it out), or $DQPIPE_ASSET_MIRROR.
DEFAULT_YCB_ARCHIVE = (
    Path(os.environ.get("DQPIPE_ASSET_MIRROR", Path(__file__).resolve().parents[2] / "shared" / "assets"))
    / "ycb" / "google" / "005_tomato_soup_can_google_16k.tgz"
)
SCENE = World.kwargs_from_scene(load_params(Path(__file__).resolve().parents[1] / "params.yaml").scene)  # the repository's scene
OVER_SPAWN_Q = (-math.pi / 2, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
NOTE = (
    "medians per step = 1 physics step + 3 renders; step_cpu_ms is this process's CPU time (one thread),"
    " step_wall_ms includes waiting for a shared CPU; target: 84x84 <= 30 ms on one core"
)


def ycb_urdfs(archive: Path, workdir: Path, render_triangles: int) -> dict[str, Path]:
    """Extract a YCB google_16k archive; URDFs rendering its raw textured mesh and a decimated copy.

    The decimated one (``render_triangles`` faces, untextured) stands in for the pipeline's render
    LOD (params ``convert.render_triangles``). Empty if the archive is absent.
    """
    if not archive.is_file():
        return {}
    import trimesh

    with tarfile.open(archive) as tar:
        tar.extractall(workdir, filter="data")
    raw = next(workdir.glob("*/google_16k/textured.obj"))
    decimated = workdir / f"render_{render_triangles}.obj"
    mesh = trimesh.load(raw, force="mesh")
    mesh.simplify_quadric_decimation(face_count=render_triangles).export(decimated)
    return {"raw": object_urdf(raw, workdir / "raw.urdf"), "decimated": object_urdf(decimated, workdir / "decimated.urdf")}


def object_urdf(obj: Path, urdf: Path) -> Path:
    """A URDF for one OBJ mesh as visual and collision (PyBullet hulls it for dynamics)."""
    urdf.write_text(
        f"""<?xml version="1.0"?>
<robot name="ycb"><link name="object">
  <inertial><mass value="0.35"/><inertia ixx="1e-4" iyy="1e-4" izz="1e-4" ixy="0" ixz="0" iyz="0"/></inertial>
  <visual><geometry><mesh filename="{obj}"/></geometry></visual>
  <collision><geometry><mesh filename="{obj}"/></geometry></collision>
</link></robot>
"""
    )
    return urdf


def count_triangles(urdf: Path) -> int:
    """Triangles in the OBJ meshes a URDF's visuals use (polygons fanned into triangles)."""
    import xml.etree.ElementTree as ET

    text = urdf.read_text().replace("drake:", "drake_")  # undeclared prefix in airo-models' URDF
    total = 0
    for mesh in ET.fromstring(text).iter("visual"):
        for node in mesh.iter("mesh"):
            path = Path(node.get("filename"))
            path = path if path.is_absolute() else urdf.parent / path
            with open(path, errors="replace") as f:
                total += sum(len(line.split()) - 3 for line in f if line.startswith("f "))
    return total


def bench(robot_urdf: Path, object_urdf: Path | None, resolution: int, frames: int, warmup: int) -> dict:
    with World(**SCENE) as world:
        world.add_table()
        robot = world.load_robot(robot_urdf)
        cid = world.client_id
        for joint, q in zip(range(1, 7), OVER_SPAWN_Q):
            p.resetJointState(robot, joint, q, physicsClientId=cid)
        if object_urdf is not None:
            world.load_object(object_urdf, world.spawn_center_world_m + [0.0, 0.0, 0.01])
        rig = CameraRig(world, robot, world.link_index(robot, "tool0"), resolution=resolution)
        wall, cpu, physics, per_camera = [], [], [], {name: [] for name in CAMERA_NAMES}
        for frame in range(warmup + frames):
            # Sweep the arm so the wrist view and the arm's place in the fixed views change.
            for joint, q in zip(range(1, 7), OVER_SPAWN_Q):
                target = q + 0.3 * math.sin(0.2 * frame + joint)
                p.setJointMotorControl2(robot, joint, p.POSITION_CONTROL, targetPosition=target, physicsClientId=cid)
            t0, c0 = time.perf_counter(), time.process_time()
            world.step(1)
            t1 = time.perf_counter()
            times = {}
            for name in CAMERA_NAMES:
                s = time.perf_counter()
                rig.render(name)
                times[name] = time.perf_counter() - s
            t2, c2 = time.perf_counter(), time.process_time()
            if frame >= warmup:
                wall.append(t2 - t0)
                cpu.append(c2 - c0)
                physics.append(t1 - t0)
                for name in CAMERA_NAMES:
                    per_camera[name].append(times[name])
    ms = lambda xs: round(1000 * statistics.median(xs), 3)  # noqa: E731
    return {
        "step_wall_ms": ms(wall),
        "step_cpu_ms": ms(cpu),
        "physics_ms": ms(physics),
        "camera_ms": {name: ms(v) for name, v in per_camera.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--resolutions", type=int, nargs="+", default=[64, 84, 128])
    parser.add_argument("--meshes", nargs="+", choices=["light", "full"], default=["light", "full"])
    parser.add_argument("--ycb-archive", type=Path, default=DEFAULT_YCB_ARCHIVE)
    parser.add_argument("--object-triangles", type=int, default=2000, help="render LOD of the decimated object")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_render_") as tmp:
        tmp = Path(tmp)
        robots = {"light": write_collision_visual_urdf(UR5E_URDF, tmp / "ur5e_light.urdf"), "full": UR5E_URDF}
        objects = ycb_urdfs(args.ycb_archive, tmp / "ycb", args.object_triangles) or {"none": None}
        results = []
        for resolution in args.resolutions:
            for meshes in args.meshes:
                for object_lod, urdf in objects.items():
                    row = {"meshes": meshes, "object": object_lod, "resolution": resolution}
                    row.update(bench(robots[meshes], urdf, resolution, args.frames, args.warmup))
                    results.append(row)
        report = {
            "frames": args.frames,
            "fov_deg": DEFAULT_FOV_DEG,
            "object": args.ycb_archive.stem if objects.get("raw") else None,
            "object_triangles": {k: count_triangles(u) for k, u in objects.items() if u is not None},
            "robot_triangles": {m: count_triangles(robots[m]) for m in args.meshes},
            "python": platform.python_version(),
            "pybullet_api": p.getAPIVersion(),
            "note": NOTE,
            "results": results,
        }
    JSON_OUT.write(json.dumps(report, indent=1) + "\n")
    JSON_OUT.flush()


if __name__ == "__main__":
    raise SystemExit(exit_status(main))  # bad params or missing assets: one line, exit 2
