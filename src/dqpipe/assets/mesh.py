"""YCB scan geometry: locate and load a raw scan, its mass properties, the convex decomposition for
collision and the decimated render mesh that keeps the texture.

Input: ``{raw_root}/{id}/google_16k/textured.obj`` with its ``textured.mtl`` and texture, in metres in the
scanner's frame (z up, not centred). Units: metres, kilograms.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import pybullet as p
import trimesh
from scipy.spatial import cKDTree

from dqpipe.errors import AssetError

Decomposition = Literal["vhacd", "coacd"]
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
    try:
        import coacd  # imported here: slow to import and only needed on request
    except ImportError:
        raise AssetError("convert.decomposition=coacd needs the coacd package: "
                         "python -m pip install -c requirements.lock -e \".[coacd]\" (or set convert.decomposition=vhacd)") from None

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


def write_render_texture(source: Path, destination: Path, max_side_px: int) -> tuple[int, int]:
    """Write the scan's texture ``source`` to ``destination`` (same format), area-averaged down so that its longer
    side is at most ``max_side_px`` pixels (0: no limit; a texture within the limit is copied byte for byte).
    Returns its (width, height) in pixels.

    Why: the cameras see an object a few dozen pixels across, while PyBullet decodes and keeps the scan's full
    texture in every process that loads the object (``benchmarks/RESULTS.md``). An area average is what a camera
    pixel integrates over the texels it covers, which the renderer's point sampling of a finer texture does not."""
    from PIL import Image  # stage-time only: the simulator never imports it

    smaller = None
    try:
        with Image.open(source) as image:
            image.load()  # decoded whole: a truncated or corrupt texture fails here, in one line, not in the renderer
            size, image_format = image.size, image.format
            scale = max_side_px / max(size) if max_side_px else 1.0
            if scale < 1.0:
                size = (max(1, round(size[0] * scale)), max(1, round(size[1] * scale)))
                if image.mode in ("P", "1", "RGBA", "LA", "PA"):
                    # PyBullet reads RGB and drops alpha; Pillow would resize a palette or 1-bit image by nearest
                    # neighbour and an alpha one premultiplied: average the colours PyBullet shows.
                    image = image.convert("RGB")
                smaller = image.resize(size, Image.Resampling.BOX)
    except (OSError, Image.DecompressionBombError) as exc:  # UnidentifiedImageError and truncated files are OSErrors
        raise AssetError(f"texture {source} is unreadable ({exc}): the scan is corrupt, delete {source.parent.parent} "
                         f"and {FETCH_FIX}") from None
    if smaller is None:
        shutil.copyfile(source, destination)
    else:
        smaller.save(destination, format=image_format, **({"quality": 95} if image_format == "JPEG" else {}))
    return size


def write_render_obj(folder: Path, render: RenderMesh, texture_name: str | None) -> None:
    """``visual.obj`` + ``visual.mtl`` in ``folder``; the mtl names ``texture_name`` (already written there)."""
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


