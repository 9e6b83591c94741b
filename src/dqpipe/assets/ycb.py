"""YCB scan → simulation-ready object: mass properties, collision hulls, render LOD, URDF, resting pose.

Input, per object: ``{raw_root}/{id}/google_16k/textured.obj`` with its ``textured.mtl`` and the texture
that the mtl's ``map_Kd`` names. The scan is in metres in the scanner's frame (z up, not centred).

Output, per object, in ``{out_root}/{id}/`` (relocatable: the URDF names its meshes relatively):

- ``collision.obj``: a convex decomposition, one ``o hull_k`` group per convex hull (PyBullet makes
  each group one convex shape of a compound).
- ``visual.obj`` + ``visual.mtl`` + the texture: the scan decimated to a triangle budget, UVs kept.
- ``{id}.urdf``: one link whose origin is the centre of mass, with the published mass and the mesh
  inertia scaled to it. Load it with ``pybullet.URDF_USE_INERTIA_FROM_FILE`` (without that flag
  PyBullet replaces the inertia by its collision-AABB estimate).

Frames: the *object frame* is the scan frame translated so that its origin is the centre of mass
(axes unchanged). The resting pose is a yaw-free rotation object → world (table normal = world +z);
any yaw about world z may be added on top of it without changing its stability. Units: metres,
radians, kilograms, seconds. Quaternions are PyBullet's (x, y, z, w).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import pybullet as p
import trimesh
from scipy.spatial import cKDTree

from dqpipe.errors import AssetError
from dqpipe.physics import TIME_STEP_S
from dqpipe.io import atomic_dir, write_json_atomic

Decomposition = Literal["vhacd", "coacd"]
MANIFEST_VERSION = 1
SCAN_SUBDIR = "google_16k"
SCAN_OBJ = "textured.obj"
SCAN_MTL = "textured.mtl"

FETCH_FIX = "run `dvc repro fetch`"


# ----------------------------------------------------------------------------------------------
# Raw scan: locate and load
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ScanFiles:
    obj: Path
    mtl: Path
    texture: Path


def scan_files(raw_root: str | Path, object_id: str) -> ScanFiles:
    """The raw scan's OBJ, MTL and texture (the one the MTL's ``map_Kd`` names); AssetError if any is missing."""
    folder = Path(raw_root) / object_id / SCAN_SUBDIR
    obj, mtl = folder / SCAN_OBJ, folder / SCAN_MTL
    for path in (obj, mtl):
        if not path.is_file():
            raise AssetError(f"raw YCB scan {path} is missing: {FETCH_FIX}")
    match = re.search(r"^\s*map_Kd\s+(.+?)\s*$", mtl.read_text(errors="replace"), flags=re.MULTILINE)
    if match is None:
        raise AssetError(f"{mtl} names no texture (map_Kd): the scan is corrupt, delete {folder.parent} and {FETCH_FIX}")
    # The texture name may carry options before it (map_Kd -s 1 1 1 file.png): the file is the last word.
    texture = folder / match.group(1).split()[-1]
    if not texture.is_file():
        raise AssetError(f"texture {texture} named by {mtl} is missing: delete {folder.parent} and {FETCH_FIX}")
    return ScanFiles(obj, mtl, texture)


def load_scan(files: ScanFiles) -> trimesh.Trimesh:
    """The textured scan as trimesh loads it (vertices split along UV seams), checked for sanity."""
    corrupt = f"raw YCB scan {files.obj} is corrupt"
    fix = f"delete {files.obj.parent.parent} and {FETCH_FIX}"
    try:
        mesh = trimesh.load(files.obj, force="mesh")
    except Exception as exc:  # trimesh raises many types on bad files
        raise AssetError(f"{corrupt} ({type(exc).__name__}): {fix}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) < 4:
        raise AssetError(f"{corrupt} (no triangles): {fix}")
    if not np.all(np.isfinite(mesh.vertices)):
        raise AssetError(f"{corrupt} (non-finite vertices): {fix}")
    extent = float(np.max(mesh.extents))
    if not 0.005 < extent < 2.0:
        raise AssetError(f"{corrupt} (size {extent:.3g} m is not a tabletop object in metres): {fix}")
    # The scan's per-corner normals split vertices inside UV charts too; merge those (UVs stay split)
    # so that connected faces are exactly the texture charts.
    mesh.merge_vertices(merge_norm=True)
    return mesh


def solid_of(scan: trimesh.Trimesh) -> trimesh.Trimesh:
    """The scan's geometry alone: vertices split only for UVs merged again, so the surface closes."""
    solid = trimesh.Trimesh(np.array(scan.vertices), np.array(scan.faces), process=True)
    solid.merge_vertices(merge_tex=True, merge_norm=True)
    return solid


# ----------------------------------------------------------------------------------------------
# Mass properties
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MassProperties:
    """Uniform-density mass properties, scan frame.

    com_scan_m: centre of mass in the scan frame (m). inertia_kgm2: 3x3 tensor about the COM, scan axes,
    for ``mass_kg``. volume_m3: the volume the density came from. source: which surface gave them:
    ``mesh`` (watertight), ``mesh_closed`` (no open edges but a few non-manifold ones, where the
    divergence theorem still holds), ``convex_hull`` (open surface: the hull overestimates volume).
    """

    mass_kg: float
    com_scan_m: np.ndarray
    inertia_kgm2: np.ndarray
    volume_m3: float
    source: str


def _closed_surface(mesh: trimesh.Trimesh) -> bool:
    """Every edge has two or more faces and the winding is consistent: volume integrals are valid."""
    _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    return bool(np.all(counts >= 2)) and mesh.is_winding_consistent


def mass_properties(solid: trimesh.Trimesh, mass_kg: float) -> MassProperties:
    """Centre of mass and inertia of ``solid`` at uniform density, scaled to ``mass_kg`` (kg)."""
    hull_volume = float(solid.convex_hull.volume)
    if solid.is_watertight and solid.volume > 0:
        body, source = solid, "mesh"
    elif _closed_surface(solid) and 0 < solid.volume <= 1.001 * hull_volume:
        body, source = solid, "mesh_closed"
    else:
        body, source = solid.convex_hull, "convex_hull"
    # trimesh's density is 1, so its mass equals the volume: scale the tensor to the published mass.
    inertia = np.array(body.moment_inertia) * (mass_kg / float(body.mass))
    inertia = 0.5 * (inertia + inertia.T)
    if np.min(np.linalg.eigvalsh(inertia)) <= 0:
        raise AssetError(f"inertia of the scan is not positive definite ({source}): the scan is corrupt, re-fetch it ({FETCH_FIX})")
    return MassProperties(mass_kg, np.array(body.center_mass), inertia, float(body.volume), source)


# ----------------------------------------------------------------------------------------------
# Collision: convex decomposition
# ----------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _quiet_c_output():
    """Silence C-level stdout/stderr (V-HACD prints its progress there) for the block."""
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


def read_obj_groups(path: str | Path) -> list[trimesh.Trimesh]:
    """The ``o``/``g`` groups of an OBJ as separate meshes (vertex indices are global in OBJ)."""
    vertices: list[list[float]] = []
    groups: list[list[list[int]]] = [[]]
    for line in Path(path).read_text().splitlines():
        head, _, rest = line.partition(" ")
        if head == "v":
            vertices.append([float(x) for x in rest.split()[:3]])
        elif head in ("o", "g"):
            if groups[-1]:
                groups.append([])
        elif head == "f":
            idx = [int(tok.split("/")[0]) for tok in rest.split()]
            idx = [i - 1 if i > 0 else len(vertices) + i for i in idx]
            groups[-1].extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    verts = np.array(vertices, dtype=float)
    meshes = []
    for faces in groups:
        if faces:
            f = np.array(faces)
            used, inverse = np.unique(f, return_inverse=True)
            meshes.append(trimesh.Trimesh(verts[used], inverse.reshape(-1, 3), process=False))
    return meshes


def decompose_vhacd(solid: trimesh.Trimesh, resolution: int, workdir: Path) -> list[trimesh.Trimesh]:
    """PyBullet's V-HACD 2 on ``solid``; ``resolution`` is its voxel budget (10k to 16M)."""
    src, dst, log = workdir / "vhacd_in.obj", workdir / "vhacd_out.obj", workdir / "vhacd.log"
    solid.export(src)
    with _quiet_c_output():
        p.vhacd(str(src), str(dst), str(log), resolution=int(resolution))
    if not dst.is_file():
        raise AssetError(f"V-HACD produced no output for {solid.metadata.get('name', 'the scan')}: try decomposition=coacd")
    return read_obj_groups(dst)


def decompose_coacd(solid: trimesh.Trimesh, threshold: float = 0.08, max_hulls: int = 32, seed: int = 0) -> list[trimesh.Trimesh]:
    """CoACD on ``solid``: ``threshold`` is its concavity tolerance (relative), ``max_hulls`` caps the hull count."""
    import coacd  # imported here: slow to import and only needed on request

    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(solid.vertices), np.asarray(solid.faces)),
        threshold=threshold,
        max_convex_hull=max_hulls,
        seed=seed,
    )
    return [trimesh.Trimesh(np.asarray(v), np.asarray(f), process=False) for v, f in parts]


def decompose(
    solid: trimesh.Trimesh,
    method: Decomposition,
    *,
    vhacd_resolution: int,
    coacd_threshold: float = 0.08,
    coacd_max_hulls: int = 32,
) -> list[trimesh.Trimesh]:
    """Convex hulls approximating ``solid`` (same frame), by ``method``."""
    if method == "vhacd":
        with tempfile.TemporaryDirectory(prefix="dqpipe-vhacd-") as tmp:
            parts = decompose_vhacd(solid, vhacd_resolution, Path(tmp))
    elif method == "coacd":
        parts = decompose_coacd(solid, coacd_threshold, coacd_max_hulls)
    else:
        raise AssetError(f"unknown decomposition {method!r}: use vhacd or coacd")
    # Re-hull each part: both tools can emit slightly non-convex or degenerate pieces.
    hulls = []
    for part in parts:
        if len(part.vertices) >= 4:
            try:
                hull = part.convex_hull
            except Exception:  # qhull fails on flat pieces: they add nothing to collisions
                continue
            if hull.volume > 1e-12:
                hulls.append(hull)
    if not hulls:
        hulls = [solid.convex_hull]
    return hulls


def write_hulls_obj(path: Path, hulls: Sequence[trimesh.Trimesh]) -> None:
    """One OBJ with an ``o hull_k`` group per hull, as PyBullet's compound-of-convex loader expects."""
    lines = ["# convex decomposition: one object per convex hull"]
    offset = 1
    for k, hull in enumerate(hulls):
        lines.append(f"o hull_{k}")
        lines.extend(f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in hull.vertices)
        lines.extend(f"f {a + offset} {b + offset} {c + offset}" for a, b, c in hull.faces)
        offset += len(hull.vertices)
    path.write_text("\n".join(lines) + "\n")


# ----------------------------------------------------------------------------------------------
# Render mesh: decimation that keeps the texture
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RenderMesh:
    """Decimated render mesh in the object frame: per-corner UVs (faces (F,3), corner_uv (F,3,2)).

    texture: ``uv`` when UVs were transferred from the scan; ``mean_colour`` when they could not be and
    the mesh carries the texture's mean colour (``mean_rgb``) instead.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    corner_uv: np.ndarray | None
    texture: str
    mean_rgb: tuple[float, float, float]
    seam_faces: int


def _closest_on_triangles(tree: cKDTree, triangles: np.ndarray, points: np.ndarray, k: int = 8):
    """Index of the closest triangle to each point and its barycentric coordinates there."""
    _, cand = tree.query(points, k=min(k, len(triangles)))
    cand = np.atleast_2d(cand)
    n, kk = cand.shape
    tris = triangles[cand.reshape(-1)]
    pts = np.repeat(points, kk, axis=0)
    closest = trimesh.triangles.closest_point(tris, pts)
    dist = np.linalg.norm(closest - pts, axis=1).reshape(n, kk)
    best = np.argmin(dist, axis=1)
    face = cand[np.arange(n), best]
    on = closest.reshape(n, kk, 3)[np.arange(n), best]
    with np.errstate(divide="ignore", invalid="ignore"):
        bary = trimesh.triangles.points_to_barycentric(triangles[face], on)
    bary = np.where(np.isfinite(bary), np.clip(bary, 0.0, 1.0), 1.0 / 3.0)  # degenerate scan faces
    return face, bary / bary.sum(axis=1, keepdims=True)


def _texture_mean_rgb(scan: trimesh.Trimesh) -> tuple[float, float, float]:
    """Area-weighted mean colour of the scan's texture, sampled at face centroids' UVs (0..1)."""
    try:
        image = np.asarray(scan.visual.material.image.convert("RGB"), dtype=float) / 255.0
        uv = scan.visual.uv[scan.faces].mean(axis=1)
        h, w = image.shape[:2]
        col = np.clip((uv[:, 0] % 1.0) * (w - 1), 0, w - 1).astype(int)
        row = np.clip((1.0 - uv[:, 1] % 1.0) * (h - 1), 0, h - 1).astype(int)
        rgb = np.average(image[row, col], axis=0, weights=scan.area_faces)
        return tuple(float(c) for c in rgb)
    except Exception:  # no texture or no UVs: a neutral grey
        return (0.6, 0.6, 0.6)


def decimate_render_mesh(scan: trimesh.Trimesh, solid: trimesh.Trimesh, max_triangles: int) -> RenderMesh:
    """Decimate ``solid`` to at most ``max_triangles`` and carry the scan's UVs over to it.

    Quadric decimation moves vertices and drops UVs, so each face corner gets the UV of the closest
    point of the scan, looked up slightly inside its own face so that it lands in that face's UV chart.
    A face whose corners land in different charts (it straddles a texture seam) would smear the atlas
    across the triangle, so it takes the UV of its centroid at all three corners (one flat colour).
    """
    target = int(max_triangles)
    mesh = solid
    for _ in range(4):  # the decimator may miss the count slightly: tighten until it fits
        if len(mesh.faces) <= max_triangles:
            break
        mesh = solid.simplify_quadric_decimation(face_count=target)
        target = int(target * 0.95)
    if len(mesh.faces) > max_triangles:
        raise AssetError(f"cannot decimate the scan to {max_triangles} triangles: raise convert.render_triangles")
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    normals = np.asarray(mesh.vertex_normals)
    mean_rgb = _texture_mean_rgb(scan)

    uv = getattr(scan.visual, "uv", None)
    if uv is None or len(uv) != len(scan.vertices):
        return RenderMesh(vertices, faces, normals, None, "mean_colour", mean_rgb, 0)

    triangles = np.asarray(scan.triangles)
    tree = cKDTree(triangles.mean(axis=1))
    charts = trimesh.graph.connected_component_labels(scan.face_adjacency, node_count=len(scan.faces))
    corners = vertices[faces]  # (F, 3, 3)
    centroids = corners.mean(axis=1, keepdims=True)
    probe = corners + 0.05 * (centroids - corners)  # just inside the face
    face_idx, bary = _closest_on_triangles(tree, triangles, probe.reshape(-1, 3))
    corner_uv = np.einsum("nk,nkj->nj", bary, uv[scan.faces[face_idx]]).reshape(-1, 3, 2)
    chart = charts[face_idx].reshape(-1, 3)
    seam = ~((chart[:, 0] == chart[:, 1]) & (chart[:, 1] == chart[:, 2]))
    if np.any(seam):
        c_face, c_bary = _closest_on_triangles(tree, triangles, centroids[seam, 0])
        c_uv = np.einsum("nk,nkj->nj", c_bary, uv[scan.faces[c_face]])
        corner_uv[seam] = c_uv[:, None, :]
    return RenderMesh(vertices, faces, normals, corner_uv, "uv", mean_rgb, int(seam.sum()))


def write_render_obj(folder: Path, render: RenderMesh, texture_name: str | None) -> None:
    """``visual.obj`` + ``visual.mtl`` in ``folder``; the mtl names ``texture_name`` (already copied there)."""
    mtl = ["newmtl material_0", "Ka 1 1 1", "Ks 0 0 0"]
    if render.texture == "uv" and texture_name:
        mtl += ["Kd 1 1 1", f"map_Kd {texture_name}"]
    else:
        mtl += ["Kd {:.4f} {:.4f} {:.4f}".format(*render.mean_rgb)]
    (folder / "visual.mtl").write_text("\n".join(mtl) + "\n")

    lines = ["mtllib visual.mtl", "o visual"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in render.vertices]
    lines += [f"vn {x:.4f} {y:.4f} {z:.4f}" for x, y, z in render.normals]
    lines.append("usemtl material_0")
    if render.corner_uv is not None:
        lines += [f"vt {u:.6f} {v:.6f}" for u, v in render.corner_uv.reshape(-1, 2)]
        for i, (a, b, c) in enumerate(render.faces + 1):
            t = 3 * i + 1
            lines.append(f"f {a}/{t}/{a} {b}/{t + 1}/{b} {c}/{t + 2}/{c}")
    else:
        lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in render.faces + 1]
    (folder / "visual.obj").write_text("\n".join(lines) + "\n")


# ----------------------------------------------------------------------------------------------
# URDF
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ContactParams:
    """Contact properties written into the URDF and used by the drop test (PyBullet's meanings)."""

    lateral_friction: float = 0.8
    rolling_friction: float = 0.0
    spinning_friction: float = 0.0
    restitution: float = 0.0


def urdf_text(object_id: str, mass: MassProperties, contact: ContactParams) -> str:
    """A one-link URDF: link origin = COM (inertial origin zero), meshes named relative to it."""
    i = mass.inertia_kgm2
    return f"""<?xml version="1.0"?>
<!-- {object_id}: generated by dqpipe.assets.ycb from the YCB Google 16k scan (CC BY 4.0, Calli et al. 2017).
     Link origin = centre of mass; load with pybullet.URDF_USE_INERTIA_FROM_FILE. -->
<robot name="{object_id}">
  <link name="base_link">
    <contact>
      <lateral_friction value="{contact.lateral_friction:g}"/>
      <rolling_friction value="{contact.rolling_friction:g}"/>
      <spinning_friction value="{contact.spinning_friction:g}"/>
      <restitution value="{contact.restitution:g}"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="{mass.mass_kg:.6g}"/>
      <inertia ixx="{i[0, 0]:.6e}" ixy="{i[0, 1]:.6e}" ixz="{i[0, 2]:.6e}" iyy="{i[1, 1]:.6e}" iyz="{i[1, 2]:.6e}" izz="{i[2, 2]:.6e}"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="visual.obj" scale="1 1 1"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="collision.obj" scale="1 1 1"/></geometry>
    </collision>
  </link>
</robot>
"""


# ----------------------------------------------------------------------------------------------
# Resting pose: drop test
# ----------------------------------------------------------------------------------------------

SIM_HZ = 1.0 / TIME_STEP_S

# Candidate start orientations (x, y, z, w), the scan's upright first: the six faces of a box down.
_S = math.sqrt(0.5)
DROP_CANDIDATES_XYZW: tuple[tuple[str, tuple[float, float, float, float]], ...] = (
    ("upright", (0.0, 0.0, 0.0, 1.0)),
    ("x+90", (_S, 0.0, 0.0, _S)),
    ("x-90", (-_S, 0.0, 0.0, _S)),
    ("y+90", (0.0, _S, 0.0, _S)),
    ("y-90", (0.0, -_S, 0.0, _S)),
    ("x180", (1.0, 0.0, 0.0, 0.0)),
)


@dataclasses.dataclass(frozen=True)
class DropResult:
    """One drop test: where the object came to rest (COM position in the world, yaw-free orientation)."""

    candidate: str
    settled: bool
    quat_xyzw: tuple[float, float, float, float]
    com_height_m: float
    lowest_m: float
    hold_drift_m: float
    hold_drift_rad: float
    stable: bool


def remove_yaw_xyzw(quat_xyzw: Sequence[float]) -> tuple[float, float, float, float]:
    """The tilt part of a rotation: q = twist_z ⊗ tilt, tilt about a horizontal axis (swing-twist)."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    n = math.hypot(w, z)
    if n < 1e-9:  # upside-down by a half turn about a horizontal axis: already yaw-free
        return (x, y, z, w)
    tw, tz = w / n, z / n  # twist about world z
    # tilt = conj(twist) ⊗ q
    qt = (tw * x + tz * y, tw * y - tz * x, tw * z - tz * w, tw * w + tz * z)
    q = np.array(qt)
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return tuple(float(v) for v in q)


def _rotate(quat_xyzw: Sequence[float], points: np.ndarray) -> np.ndarray:
    r = np.array(p.getMatrixFromQuaternion(list(quat_xyzw))).reshape(3, 3)
    return points @ r.T


def _angle_between(q1: Sequence[float], q2: Sequence[float]) -> float:
    d = abs(float(np.dot(np.asarray(q1) / np.linalg.norm(q1), np.asarray(q2) / np.linalg.norm(q2))))
    return 2.0 * math.acos(min(1.0, d))


def drop_test(
    urdf_path: Path,
    hull_points: np.ndarray,
    *,
    drop_seconds: float,
    drop_height_m: float,
    contact: ContactParams,
    hold_seconds: float = 1.0,
    settle_linear_mps: float = 0.005,
    settle_angular_radps: float = 0.05,
    sink_tolerance_m: float = 0.002,
    hold_tolerance_m: float = 0.001,
    hold_tolerance_rad: float = 0.02,
    candidates=DROP_CANDIDATES_XYZW,
) -> tuple[DropResult, list[DropResult]]:
    """Drop the object on a plane (the table top, z = 0) from each candidate orientation; pick a rest.

    Each drop starts ``drop_height_m`` above the object's lowest point and runs ``drop_seconds`` at
    240 Hz. It has *settled* when linear and angular speeds are below ``settle_*``. It is then re-placed
    exactly at its yaw-free resting pose with zero velocity (as the env will place it) and held for
    ``hold_seconds``: it is *stable* if it drifts less than ``hold_tolerance_*`` and never sinks below
    ``-sink_tolerance_m``. The scan's upright wins if stable; otherwise the stable candidate with the
    lowest COM; if none is stable, the one with the least drift (``stable`` false). ``hull_points``:
    collision vertices, object frame (m), used for the lowest point.
    """
    cid = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setTimeStep(1.0 / SIM_HZ, physicsClientId=cid)
        plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid), physicsClientId=cid)
        p.changeDynamics(
            plane, -1, lateralFriction=contact.lateral_friction, rollingFriction=contact.rolling_friction,
            spinningFriction=contact.spinning_friction, restitution=contact.restitution, physicsClientId=cid,
        )
        body = p.loadURDF(str(urdf_path), flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        # PyBullet's base pose is the inertial frame, which it turns to the principal axes of the
        # inertia: convert to and from the URDF link frame (whose origin is the same point, the COM).
        local_xyzw = p.getDynamicsInfo(body, -1, physicsClientId=cid)[4]
        _, local_inv = p.invertTransform([0, 0, 0], local_xyzw)

        def set_link_pose(xyz, quat):
            _, q = p.multiplyTransforms([0, 0, 0], quat, [0, 0, 0], local_xyzw)
            p.resetBasePositionAndOrientation(body, list(xyz), q, physicsClientId=cid)
            p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=cid)

        def link_pose():
            pos, q = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            return pos, p.multiplyTransforms([0, 0, 0], q, [0, 0, 0], local_inv)[1]

        def lowest(quat, z):
            return float(np.min(_rotate(quat, hull_points)[:, 2]) + z)

        def run(steps):
            low = math.inf
            for _ in range(steps):
                p.stepSimulation(physicsClientId=cid)
                pos, quat = link_pose()
                low = min(low, lowest(quat, pos[2]))
            return low

        results = []
        for name, start in candidates:
            z0 = -lowest(start, 0.0) + drop_height_m
            set_link_pose([0, 0, z0], start)
            run(max(1, round(drop_seconds * SIM_HZ)))  # the impact may dip transiently: not judged
            lin, ang = p.getBaseVelocity(body, physicsClientId=cid)
            settled = np.linalg.norm(lin) < settle_linear_mps and np.linalg.norm(ang) < settle_angular_radps
            pos, quat = link_pose()
            low = lowest(quat, pos[2])
            rest = remove_yaw_xyzw(quat)
            # Hold test: exactly as a user will place it.
            set_link_pose([0, 0, pos[2]], rest)
            hold_low = run(max(1, round(hold_seconds * SIM_HZ)))
            pos2, quat2 = link_pose()
            drift = float(np.linalg.norm(np.subtract(pos2, [0, 0, pos[2]])))
            drift_rad = _angle_between(quat2, rest)
            stable = (
                bool(settled)
                and drift < hold_tolerance_m
                and drift_rad < hold_tolerance_rad
                and min(low, hold_low) >= -sink_tolerance_m
            )
            result = DropResult(name, bool(settled), rest, float(pos[2]), hold_low, drift, drift_rad, stable)
            results.append(result)
            if stable and name == candidates[0][0]:
                return result, results
        stable = [r for r in results if r.stable]
        if stable:
            return min(stable, key=lambda r: r.com_height_m), results
        return min(results, key=lambda r: r.hold_drift_m + 0.05 * r.hold_drift_rad), results
    finally:
        p.disconnect(physicsClientId=cid)


# ----------------------------------------------------------------------------------------------
# Grasp-target features in the resting pose
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Footprint:
    """The object's shadow on the table in its resting pose (object at yaw 0), world-axis-aligned.

    principal_yaw_rad: angle about +z from world x to the footprint's long axis, in (-pi/2, pi/2].
    symmetry: 'continuous' (near-circular), 2 (unchanged by a half turn), or 1.
    iou_half_turn / iou_min_turns: overlap of the footprint with itself turned by 180° / by the worst of
    30°, 45°, 60°, 90° (about its area centroid): the evidence for ``symmetry``.
    """

    principal_yaw_rad: float
    symmetry: str | int
    extent_major_m: float
    extent_minor_m: float
    iou_half_turn: float
    iou_min_turns: float


def _occupancy(xy: np.ndarray, half: float, cells: int) -> np.ndarray:
    idx = np.clip(((xy + half) / (2 * half) * cells).astype(int), 0, cells - 1)
    grid = np.zeros((cells, cells), dtype=bool)
    grid[idx[:, 0], idx[:, 1]] = True
    # Closing by one cell fills the gaps between sampled points.
    pad = np.pad(grid, 1)
    dil = pad.copy()
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            dil |= np.roll(np.roll(pad, dx, 0), dy, 1)
    ero = dil.copy()
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            ero &= np.roll(np.roll(dil, dx, 0), dy, 1)
    return ero[1:-1, 1:-1]


def footprint(points_rest: np.ndarray, cells: int = 96, continuous_iou: float = 0.9, half_turn_iou: float = 0.9) -> Footprint:
    """Footprint features of surface points ``points_rest`` (object in its resting orientation, m)."""
    xy = points_rest[:, :2]
    half = float(np.max(np.abs(xy - xy.mean(axis=0)))) * 1.5 + 1e-6
    base = xy - xy.mean(axis=0)
    grid = _occupancy(base, half, cells)
    # Re-centre on the area centroid, the centre of any symmetry of the shape.
    centres = (np.argwhere(grid) + 0.5) / cells * (2 * half) - half
    base = base - centres.mean(axis=0)
    grid = _occupancy(base, half, cells)
    area_xy = (np.argwhere(grid) + 0.5) / cells * (2 * half) - half

    cov = np.cov(area_xy.T)
    evals, evecs = np.linalg.eigh(cov)
    major = evecs[:, np.argmax(evals)]
    yaw = math.atan2(major[1], major[0])
    if yaw <= -math.pi / 2:
        yaw += math.pi
    elif yaw > math.pi / 2:
        yaw -= math.pi
    along = area_xy @ major
    across = area_xy @ np.array([-major[1], major[0]])
    cell = 2 * half / cells

    def iou(angle):
        c, s = math.cos(angle), math.sin(angle)
        turned = _occupancy(base @ np.array([[c, s], [-s, c]]), half, cells)
        return float((grid & turned).sum() / max(1, (grid | turned).sum()))

    iou_half = iou(math.pi)
    iou_min = min(iou(math.radians(a)) for a in (30, 45, 60, 90))
    if iou_min >= continuous_iou:
        symmetry: str | int = "continuous"
    elif iou_half >= half_turn_iou:
        symmetry = 2
    else:
        symmetry = 1
    return Footprint(
        yaw, symmetry, float(np.ptp(along) + cell), float(np.ptp(across) + cell), iou_half, iou_min
    )


# ----------------------------------------------------------------------------------------------
# One object, all objects
# ----------------------------------------------------------------------------------------------


def convert_object(
    raw_root: str | Path,
    out_root: str | Path,
    object_id: str,
    mass_kg: float,
    *,
    decomposition: Decomposition,
    render_triangles: int,
    vhacd_resolution: int,
    drop_seconds: float,
    drop_height_m: float,
    contact: ContactParams = ContactParams(),
    coacd_threshold: float = 0.08,
    coacd_max_hulls: int = 32,
) -> dict:
    """Convert one raw scan ``{raw_root}/{object_id}/google_16k`` into ``{out_root}/{object_id}/``.

    The folder is built in a temporary sibling and renamed into place. Returns the object's manifest
    entry; its paths are relative to ``out_root.parent`` (``data/ycb`` in the pipeline).
    """
    if not mass_kg > 0:
        raise AssetError(f"mass of {object_id} must be > 0 kg, got {mass_kg!r}: fix dqpipe/assets/ycb_objects.csv")
    started = time.perf_counter()
    raw_root, out_root = Path(raw_root), Path(out_root)
    files = scan_files(raw_root, object_id)
    scan = load_scan(files)
    solid = solid_of(scan)
    mass = mass_properties(solid, mass_kg)

    # Object frame: the scan frame moved to the centre of mass.
    scan.apply_translation(-mass.com_scan_m)
    solid.apply_translation(-mass.com_scan_m)
    hulls = decompose(
        solid, decomposition, vhacd_resolution=vhacd_resolution,
        coacd_threshold=coacd_threshold, coacd_max_hulls=coacd_max_hulls,
    )
    render = decimate_render_mesh(scan, solid, render_triangles)

    folder = out_root / object_id
    with atomic_dir(folder) as tmp:
        texture_name = files.texture.name
        if render.texture == "uv":
            shutil.copyfile(files.texture, tmp / texture_name)
        write_render_obj(tmp, render, texture_name)
        write_hulls_obj(tmp / "collision.obj", hulls)
        urdf_name = f"{object_id}.urdf"
        (tmp / urdf_name).write_text(urdf_text(object_id, mass, contact))
        hull_points = np.vstack([h.vertices for h in hulls])
        rest, tried = drop_test(
            tmp / urdf_name, hull_points, drop_seconds=drop_seconds, drop_height_m=drop_height_m, contact=contact
        )

    rest_points = _rotate(rest.quat_xyzw, np.vstack([solid.vertices, solid.triangles_center]))
    feet = footprint(rest_points)
    lo, hi = rest_points.min(axis=0), rest_points.max(axis=0)
    rel = Path(out_root.name) / object_id  # relative to out_root.parent (data/ycb)
    notes = []
    if mass.source != "mesh":
        notes.append(f"scan is not watertight: inertia from {mass.source}")
    if render.texture != "uv":
        notes.append("UVs lost in decimation: render mesh carries the texture's mean colour")
    if not rest.stable:
        notes.append("no candidate pose passed the hold test: resting pose is the least drifting one")
    return {
        "mass_kg": float(mass_kg),
        "volume_m3": mass.volume_m3,
        "inertia_source": mass.source,
        "watertight": mass.source == "mesh",
        "com_scan_m": [float(v) for v in mass.com_scan_m],
        "inertia_kgm2": [[float(v) for v in row] for row in mass.inertia_kgm2],
        "size_m": [float(v) for v in hi - lo],
        "top_height_m": float(rest.com_height_m + hi[2]),
        "resting_pose": {
            "quat_xyzw": list(rest.quat_xyzw),
            "com_height_m": rest.com_height_m,
            "candidate": rest.candidate,
            "stable": rest.stable,
            "hold_drift_m": rest.hold_drift_m,
            "candidates_tried": [r.candidate for r in tried],
        },
        "principal_yaw_rad": feet.principal_yaw_rad,
        "symmetry": feet.symmetry,
        "footprint_m": [feet.extent_major_m, feet.extent_minor_m],
        "symmetry_iou": {"half_turn": feet.iou_half_turn, "min_turns": feet.iou_min_turns},
        "triangles": {"raw": int(len(scan.faces)), "render": int(len(render.faces)), "collision_hulls": len(hulls)},
        "render_texture": render.texture,
        "render_seam_faces": render.seam_faces,
        "decomposition": decomposition,
        "contact": dataclasses.asdict(contact),
        "paths": {
            "folder": rel.as_posix(),
            "urdf": (rel / urdf_name).as_posix(),
            "visual": (rel / "visual.obj").as_posix(),
            "collision": (rel / "collision.obj").as_posix(),
        },
        "notes": notes,
        "convert_seconds": round(time.perf_counter() - started, 3),
    }


def convert_all(raw_root: str | Path, out_root: str | Path, object_ids: Sequence[str], convert_params, *, contact: ContactParams = ContactParams()) -> dict:
    """Convert every object; return the manifest ``{"version", "objects": {id: entry}}``.

    ``convert_params``: a :class:`dqpipe.config.ConvertParams`. Masses come from the YCB catalogue.
    Every scan is checked to exist before any work starts, so a missing one fails fast.
    """
    from dqpipe.assets.catalogue import ycb_objects

    catalogue = ycb_objects()
    for object_id in object_ids:
        if object_id not in catalogue:
            raise AssetError(f"unknown YCB object {object_id!r}: add it to dqpipe/assets/ycb_objects.csv")
        scan_files(raw_root, object_id)
    objects = {}
    for object_id in object_ids:
        objects[object_id] = convert_object(
            raw_root, out_root, object_id, catalogue[object_id].mass_kg,
            decomposition=convert_params.decomposition,
            render_triangles=convert_params.render_triangles,
            vhacd_resolution=convert_params.vhacd_resolution,
            drop_seconds=convert_params.drop_seconds,
            drop_height_m=convert_params.drop_height_m,
            contact=contact,
        )
    return {
        "version": MANIFEST_VERSION,
        "params": dataclasses.asdict(convert_params),
        "objects": objects,
    }


def write_manifest(path: str | Path, manifest: dict) -> None:
    """Write the manifest JSON atomically."""
    write_json_atomic(path, manifest)
