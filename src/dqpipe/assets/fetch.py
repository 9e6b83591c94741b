"""Download, extract and verify the upstream assets: atomic and traversal-safe.

Two downloads, both through :func:`urllib.request.urlopen`, so an ``http(s)://`` base URL and a
``file://`` offline mirror take the same code path:

- YCB Google-16k scans, ``{ycb_base_url}/google/{id}_google_16k.tgz``, become
  ``{ycb_out}/{id}/google_16k/{textured.obj, textured.mtl, <texture named in the mtl>}``.
- The Robotiq 3F description at a pinned commit, ``{robotiq_base_url}/{commit}.tar.gz``, becomes
  ``{robotiq_out}/robotiq-{commit}/...`` (the archive's top folder, as GitHub names it).

Each output folder also gets ``manifest.json``: the size and sha256 of every archive (not its URL, so the
same archives from a mirror at another path make the same output).

Nothing half-done is ever left as an output: every archive is streamed to a temporary file,
extracted into a temporary folder, verified, and only then is the whole output folder renamed
into place (:func:`dqpipe.io.atomic_dir`). A re-run rebuilds the folder from scratch and
replaces the old one, so running twice gives the same files.
"""

from __future__ import annotations

import gzip
import hashlib
import http.client
import re
import shutil
import tarfile
import urllib.error
import urllib.parse
import urllib.request
import zlib
from collections.abc import Callable, Iterable
from pathlib import Path, PurePosixPath

from dqpipe.assets.catalogue import validate_object_ids
from dqpipe.config import AssetsParams
from dqpipe.errors import AssetError, ConfigError
from dqpipe.io import atomic_dir, write_json_atomic

URL_SCHEMES = ("http", "https", "file")
CHUNK_BYTES = 1 << 20  # streamed download chunk: archives never sit in memory whole
MANIFEST_NAME = "manifest.json"
OUT_DIR_MODE = 0o755  # atomic_dir's mkdtemp makes 0700 folders; outputs are readable like any extracted one
YCB_KEEP = ("textured.obj", "textured.mtl")  # plus the texture(s) the mtl names
ROBOTIQ_PACKAGE = "robotiq_3f_gripper_visualization"
_COMMIT_RE = re.compile(r"[0-9a-f]{40}")  # a full sha: a branch or tag name moves, and the assets with it
_MIRROR_HINT = (
    "check the network, or use an offline mirror: set assets.{key} to a file:// URL, "
    "e.g. `dvc exp run -S assets.{key}=file:///path/to/mirror/{what}`"
)

Progress = Callable[[str], None]


def _one_line(text: object) -> str:
    """Collapse whitespace so an error from below never breaks the one-line rule."""
    return " ".join(str(text).split())


def _check_base_url(base_url: str, key: str) -> str:
    """Return ``base_url`` without a trailing slash; ConfigError if its scheme is not fetchable."""
    scheme = urllib.parse.urlsplit(base_url).scheme.lower()
    if scheme not in URL_SCHEMES:
        raise ConfigError(
            f"assets.{key}={base_url!r} is not a URL fetch can read: use http://, https:// or a file:// URL "
            f"to an offline mirror (e.g. file:///path/to/mirror)"
        )
    return base_url.rstrip("/")


def _check_commit(commit: str) -> str:
    # Also the archive's file and folder name, so nothing but hex digits reaches a path.
    if not _COMMIT_RE.fullmatch(commit):
        raise ConfigError(
            f"assets.robotiq_commit={commit!r} is not a commit id: use the full 40-hex-digit sha in lowercase, "
            f"e.g. 45196f6558fe8ba9d89bc8a105396c68c3e7e892"
        )
    return commit


def download(url: str, dest: Path, timeout_s: float, mirror_key: str, mirror_what: str) -> dict:
    """Stream ``url`` to ``dest`` in chunks; return ``{"url", "bytes", "sha256"}``.

    ``timeout_s`` (seconds) bounds each socket operation of an http(s) download. On any failure
    ``dest`` is removed and an AssetError names the URL and how to point
    ``assets.{mirror_key}`` at an offline mirror.
    """
    hint = _MIRROR_HINT.format(key=mirror_key, what=mirror_what)
    digest = hashlib.sha256()
    size = 0
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as response, open(dest, "wb") as out:
            expected = response.headers.get("Content-Length")
            while chunk := response.read(CHUNK_BYTES):
                out.write(chunk)
                digest.update(chunk)
                size += len(chunk)
        if expected is not None and expected.isdigit() and int(expected) != size:
            raise AssetError(f"download of {url} stopped after {size} of {expected} bytes: re-run to retry, or {hint}")
    except urllib.error.HTTPError as exc:
        dest.unlink(missing_ok=True)
        raise AssetError(f"cannot download {url}: HTTP {exc.code} {_one_line(exc.reason)}; {hint}") from None
    except urllib.error.URLError as exc:
        dest.unlink(missing_ok=True)
        raise AssetError(f"cannot download {url}: {_one_line(exc.reason)}; {hint}") from None
    except (OSError, http.client.HTTPException) as exc:  # timeouts, resets, truncated bodies
        dest.unlink(missing_ok=True)
        raise AssetError(f"cannot download {url}: {_one_line(exc) or type(exc).__name__}; {hint}") from None
    except BaseException:
        dest.unlink(missing_ok=True)
        raise
    return {"url": url, "bytes": size, "sha256": digest.hexdigest()}


def _archive_record(record: dict) -> dict:
    """What an output manifest keeps of a :func:`download` record: the archive's bytes and sha256, not its URL.
    The URL says where this machine's mirror lies (``params.yaml`` and ``dvc.lock`` keep it): in the output it made
    the same archives fetched from a mirror at another path a different output, re-running every later stage."""
    return {key: value for key, value in record.items() if key != "url"}


def _unsafe_reason(member: tarfile.TarInfo) -> str | None:
    """Why a tar member may not be extracted, or None if it is a plain file/folder inside the target."""
    name = PurePosixPath(member.name)
    if name.is_absolute() or member.name.startswith("\\") or re.match(r"[A-Za-z]:", member.name):
        return "an absolute path"
    if ".." in name.parts:
        return "a path that escapes the target folder"
    if not (member.isfile() or member.isdir()):
        return "a link or special file"
    return None


def extract_archive(archive: Path, dest: Path, url: str) -> None:
    """Extract the gzip'd tar ``archive`` (downloaded from ``url``) into the empty folder ``dest``.

    Refuses, before writing anything, any member that is absolute, escapes ``dest`` through
    ``..``, or is a link or device; then extracts with tarfile's ``"data"`` filter, which checks
    the same again. A corrupt or truncated archive raises an AssetError naming ``url``.
    """
    # What a damaged archive raises; other OSErrors (disk full, permissions) keep their own message.
    corrupt = (tarfile.ReadError, tarfile.CompressionError, gzip.BadGzipFile, EOFError, zlib.error)
    try:
        with tarfile.open(archive, "r:gz") as tar:
            members = tar.getmembers()  # reads the whole archive: truncation shows up here
            for member in members:
                reason = _unsafe_reason(member)
                if reason:
                    raise AssetError(
                        f"archive {url} holds {reason} ({member.name!r}): refusing to extract it; "
                        f"replace the archive with a genuine copy"
                    )
            tar.extractall(dest, members=members, filter="data")
    except tarfile.FilterError as exc:
        raise AssetError(f"archive {url} holds an unsafe member ({_one_line(exc)}): refusing to extract it") from None
    except corrupt as exc:
        raise AssetError(
            f"archive {url} is corrupt ({_one_line(exc) or type(exc).__name__}): "
            f"re-run to download it again, or replace it in the mirror"
        ) from None


def mtl_textures(mtl_text: str) -> list[str]:
    """Texture file names (relative paths) that a Wavefront ``.mtl`` maps as ``map_Kd``.

    The file name is the line's last token: ``map_Kd`` may carry options such as ``-s 1 1 1``.
    """
    names = []
    for line in mtl_text.splitlines():
        tokens = line.split()
        if len(tokens) >= 2 and tokens[0] == "map_Kd":
            names.append(tokens[-1].replace("\\", "/"))
    return list(dict.fromkeys(names))


def _verify_ycb(object_id: str, folder: Path, url: str) -> list[str]:
    """Check an extracted ``{id}/google_16k`` folder; return the file names to keep."""
    where = f"{object_id}/google_16k"
    for name in YCB_KEEP:
        path = folder / name
        if not path.is_file() or path.stat().st_size == 0:
            raise AssetError(
                f"archive {url} has no non-empty {where}/{name}: it is not a YCB google_16k archive; "
                f"check assets.ycb_base_url"
            )
    textures = mtl_textures((folder / "textured.mtl").read_text(errors="replace"))
    if not textures:
        raise AssetError(f"{where}/textured.mtl in {url} names no texture (map_Kd line): replace the archive")
    for texture in textures:
        parts = PurePosixPath(texture).parts
        if PurePosixPath(texture).is_absolute() or ".." in parts:
            raise AssetError(
                f"{where}/textured.mtl in {url} names texture {texture!r} outside its folder: replace the archive"
            )
        path = folder / texture
        if not path.is_file() or path.stat().st_size == 0:
            raise AssetError(
                f"texture {texture!r} named in {where}/textured.mtl (map_Kd) is missing or empty in {url}: "
                f"replace the archive with one that holds it"
            )
    return [*YCB_KEEP, *textures]


def _clear_stale_temporaries(out_dir: Path) -> None:
    # A killed earlier run can leave atomic_dir's hidden temporaries beside out_dir; they are
    # never outputs, only clutter (and disk), so remove them before starting again.
    if out_dir.parent.is_dir():
        for stale in [*out_dir.parent.glob(f".{out_dir.name}.*.tmp"), out_dir.parent / f".{out_dir.name}.old"]:
            if stale.is_dir():
                shutil.rmtree(stale, ignore_errors=True)


def _say(progress: Progress | None, text: str) -> None:
    if progress is not None:
        progress(text)


def _describe(record: dict) -> str:
    return f"{record['bytes'] / 1e6:.1f} MB, sha256 {record['sha256'][:12]}"


def fetch_ycb(
    object_ids: Iterable[str],
    base_url: str,
    out_dir: str | Path,
    timeout_s: float,
    progress: Progress | None = print,
) -> dict[str, Path]:
    """Fetch the Google-16k scans of ``object_ids`` into ``out_dir``; return ``{id: google_16k folder}``.

    ``out_dir`` is replaced as a whole only once every archive is downloaded, extracted and
    verified; it then holds ``{id}/google_16k/`` per object and ``manifest.json``. Unknown ids raise
    ConfigError listing the valid ones; download and archive problems raise AssetError.
    ``timeout_s`` is in seconds. ``progress`` gets one line per archive (None: silent).
    """
    object_ids = tuple(dict.fromkeys(object_ids))
    validate_object_ids(object_ids, where="objects")
    base_url = _check_base_url(base_url, "ycb_base_url")
    out_dir = Path(out_dir)
    _clear_stale_temporaries(out_dir)
    manifest: dict[str, dict] = {}
    with atomic_dir(out_dir) as staging:
        staging.chmod(OUT_DIR_MODE)
        work = staging / ".work"  # archives and raw extractions: never part of the output
        work.mkdir()
        for object_id in object_ids:
            url = f"{base_url}/google/{object_id}_google_16k.tgz"
            archive = work / f"{object_id}_google_16k.tgz"
            record = download(url, archive, timeout_s, "ycb_base_url", "ycb")
            extracted = work / object_id
            extracted.mkdir()
            extract_archive(archive, extracted, url)
            source = extracted / object_id / "google_16k"
            keep = _verify_ycb(object_id, source, url)
            target = staging / object_id / "google_16k"
            target.mkdir(parents=True)
            for name in keep:
                (target / name).parent.mkdir(parents=True, exist_ok=True)
                (source / name).replace(target / name)
            shutil.rmtree(extracted)
            archive.unlink()
            manifest[object_id] = _archive_record(record)
            _say(progress, f"fetch: {object_id} ({_describe(record)}) from {url}")
        shutil.rmtree(work)
        write_json_atomic(staging / MANIFEST_NAME, {"archives": manifest})
    return {object_id: out_dir / object_id / "google_16k" for object_id in object_ids}


def _verify_robotiq(root: Path, url: str) -> None:
    package = root / ROBOTIQ_PACKAGE
    if not any((package / "cfg").glob("*.xacro")):
        raise AssetError(
            f"archive {url} has no {root.name}/{ROBOTIQ_PACKAGE}/cfg/*.xacro: "
            f"check assets.robotiq_base_url and assets.robotiq_commit"
        )
    meshes = package / "meshes"
    if not meshes.is_dir() or not any(p.is_file() for p in meshes.rglob("*")):
        raise AssetError(
            f"archive {url} has no meshes under {root.name}/{ROBOTIQ_PACKAGE}/meshes: check assets.robotiq_base_url"
        )


def fetch_robotiq(
    base_url: str,
    commit: str,
    out_dir: str | Path,
    timeout_s: float,
    progress: Progress | None = print,
) -> Path:
    """Fetch the Robotiq description at ``commit`` into ``out_dir``; return ``out_dir/robotiq-{commit}``.

    ``out_dir`` is replaced as a whole only after the archive is extracted and verified (3F xacro
    and meshes present); it then holds the archive's top folder and ``manifest.json``.
    ``timeout_s`` is in seconds. ``progress`` gets one line (None: silent).
    """
    base_url = _check_base_url(base_url, "robotiq_base_url")
    commit = _check_commit(commit)
    out_dir = Path(out_dir)
    top = f"robotiq-{commit}"  # GitHub's name for an archive's top folder
    url = f"{base_url}/{commit}.tar.gz"
    _clear_stale_temporaries(out_dir)
    with atomic_dir(out_dir) as staging:
        staging.chmod(OUT_DIR_MODE)
        work = staging / ".work"
        work.mkdir()
        archive = work / f"{commit}.tar.gz"
        record = download(url, archive, timeout_s, "robotiq_base_url", "robotiq")
        extracted = work / "extracted"
        extracted.mkdir()
        extract_archive(archive, extracted, url)
        if not (extracted / top).is_dir():
            found = ", ".join(sorted(p.name for p in extracted.iterdir())) or "nothing"
            raise AssetError(f"archive {url} has no top folder {top}/ (found {found}): check assets.robotiq_commit")
        _verify_robotiq(extracted / top, url)
        (extracted / top).replace(staging / top)
        shutil.rmtree(work)
        write_json_atomic(staging / MANIFEST_NAME, {"commit": commit, "root": top, "archive": _archive_record(record)})
    _say(progress, f"fetch: robotiq {commit[:12]} ({_describe(record)}) from {url}")
    return out_dir / top


def fetch_all(
    assets: AssetsParams,
    object_ids: Iterable[str],
    ycb_out: str | Path,
    robotiq_out: str | Path,
    progress: Progress | None = print,
) -> tuple[dict[str, Path], Path]:
    """The fetch stage: every YCB object in ``object_ids`` and the Robotiq description.

    All settings are checked before the first download, so a typo fails in a second, not after
    minutes of downloading. Returns ``(fetch_ycb's mapping, fetch_robotiq's folder)``.
    """
    object_ids = tuple(object_ids)
    validate_object_ids(object_ids, where="objects")
    _check_base_url(assets.ycb_base_url, "ycb_base_url")
    _check_base_url(assets.robotiq_base_url, "robotiq_base_url")
    _check_commit(assets.robotiq_commit)
    ycb = fetch_ycb(object_ids, assets.ycb_base_url, ycb_out, assets.timeout_s, progress)
    robotiq = fetch_robotiq(assets.robotiq_base_url, assets.robotiq_commit, robotiq_out, assets.timeout_s, progress)
    return ycb, robotiq
