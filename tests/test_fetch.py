"""The fetch stage: offline mirror and http through one code path, atomic outputs, safe extraction."""

from __future__ import annotations

import functools
import hashlib
import http.server
import io
import subprocess
import sys
import tarfile
import threading
from pathlib import Path

import pytest
import yaml

from conftest import find_asset_mirror
from dqpipe.assets.fetch import fetch_all, fetch_robotiq, fetch_ycb, mtl_textures
from dqpipe.config import AssetsParams
from dqpipe.errors import AssetError, ConfigError

# The mirror as every other test finds it ($DQPIPE_ASSET_MIRROR, else shared/assets beside the checkout). Regression:
# a fixed /work/shared/assets skipped the whole file wherever the mirror lay elsewhere, even under CI.
MIRROR = find_asset_mirror() or Path("/nonexistent-asset-mirror")
YCB_MIRROR_URL = f"file://{MIRROR}/ycb"
ROBOTIQ_MIRROR_URL = f"file://{MIRROR}/robotiq"
COMMIT = "45196f6558fe8ba9d89bc8a105396c68c3e7e892"
REPO = Path(__file__).resolve().parents[1]
OBJECTS = ("061_foam_brick", "037_scissors")  # the two smallest archives of the mirror

pytestmark = pytest.mark.usefixtures("asset_mirror")  # skips without the mirror, fails under CI


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): sha256(p) for p in sorted(root.rglob("*")) if p.is_file()}


def make_tgz(path: Path, files: dict[str, bytes], extra: list[tarfile.TarInfo] = ()) -> Path:
    """Write a gzip'd tar of ``files`` (name -> content) plus raw ``extra`` members (links, ...)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with tarfile.open(path, "w:gz") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        for info in extra:
            tar.addfile(info)
    return path


def ycb_files(object_id: str, mtl: bytes = b"newmtl m\nmap_Kd texture_map.jpg \n", texture: bool = True) -> dict:
    root = f"{object_id}/google_16k"
    files = {f"{root}/textured.obj": b"mtllib textured.mtl\nv 0 0 0\n", f"{root}/textured.mtl": mtl}
    if texture:
        files[f"{root}/texture_map.jpg"] = b"\xff\xd8not-really-a-jpeg"
    return files


def crafted_mirror(tmp_path: Path, object_id: str, files: dict, extra=()) -> str:
    """A one-archive YCB mirror in tmp_path; returns its file:// base URL."""
    make_tgz(tmp_path / "mirror" / "google" / f"{object_id}_google_16k.tgz", files, extra)
    return f"file://{tmp_path / 'mirror'}"


def assert_no_output(out: Path) -> None:
    """Neither the output nor any temporary beside it survives a failed fetch."""
    assert not out.exists()
    if out.parent.exists():
        assert list(out.parent.iterdir()) == []


def test_fetch_all_from_offline_mirror(tmp_path):
    assets = AssetsParams(YCB_MIRROR_URL, ROBOTIQ_MIRROR_URL, COMMIT, timeout_s=5.0)
    ycb_out, robotiq_out = tmp_path / "data/ycb/raw", tmp_path / "data/robotiq/raw"
    folders, robotiq_root = fetch_all(assets, OBJECTS, ycb_out, robotiq_out, progress=None)

    assert sorted(p.name for p in ycb_out.iterdir()) == sorted([*OBJECTS, "manifest.json"])
    manifest = yaml.safe_load((ycb_out / "manifest.json").read_text())
    for object_id in OBJECTS:
        folder = folders[object_id]
        assert folder == ycb_out / object_id / "google_16k"
        # Only what the converter needs: the mesh, its material and the texture the mtl names.
        assert sorted(p.name for p in folder.iterdir()) == ["texture_map.jpg", "textured.mtl", "textured.obj"]
        assert (folder / "texture_map.jpg").stat().st_size > 1000
        archive = MIRROR / "ycb" / "google" / f"{object_id}_google_16k.tgz"
        assert manifest["archives"][object_id]["sha256"] == sha256(archive)
        assert "url" not in manifest["archives"][object_id]

    assert robotiq_root == robotiq_out / f"robotiq-{COMMIT}"
    assert sorted(p.name for p in robotiq_out.iterdir()) == ["manifest.json", f"robotiq-{COMMIT}"]
    package = robotiq_root / "robotiq_3f_gripper_visualization"
    assert (package / "cfg" / "robotiq-3f-gripper_articulated.xacro").is_file()
    assert (package / "meshes" / "robotiq-3f-gripper_articulated" / "collision" / "palm.STL").stat().st_size > 0
    robotiq_manifest = yaml.safe_load((robotiq_out / "manifest.json").read_text())
    assert robotiq_manifest["archive"]["sha256"] == sha256(MIRROR / "robotiq" / f"{COMMIT}.tar.gz")
    # No temporaries (downloads, staging folders) are left beside the outputs.
    assert [p.name for p in ycb_out.parent.iterdir()] == ["raw"]
    assert [p.name for p in robotiq_out.parent.iterdir()] == ["raw"]


def test_the_same_archives_from_a_mirror_at_another_path_give_the_same_output(tmp_path):
    """Regression: the manifests recorded each archive's URL, so a mirror moved (another checkout, CI's clone, a
    user's mount) made fetch's outputs differ and DVC re-ran convert, scene and the training after them."""
    import shutil

    moved = tmp_path / "moved-mirror"
    (moved / "ycb" / "google").mkdir(parents=True)
    shutil.copy(MIRROR / "ycb" / "google" / f"{OBJECTS[0]}_google_16k.tgz", moved / "ycb" / "google")
    shutil.copytree(MIRROR / "robotiq", moved / "robotiq")
    outputs = []
    for i, root in enumerate((MIRROR, moved)):
        assets = AssetsParams(f"file://{root}/ycb", f"file://{root}/robotiq", COMMIT, timeout_s=5.0)
        fetch_all(assets, OBJECTS[:1], tmp_path / f"{i}/ycb", tmp_path / f"{i}/robotiq", progress=None)
        outputs.append((tree_digest(tmp_path / f"{i}/ycb"), tree_digest(tmp_path / f"{i}/robotiq")))
    assert outputs[0] == outputs[1]


def test_rerun_replaces_output_with_identical_files(tmp_path):
    out = tmp_path / "raw"
    fetch_ycb(OBJECTS[:1], YCB_MIRROR_URL, out, 5.0, progress=None)
    first = tree_digest(out)
    (out / "leftover.txt").write_text("from an older run")
    (tmp_path / ".raw.killed.tmp").mkdir()  # what a killed run's staging folder looks like
    fetch_ycb(OBJECTS[:1], YCB_MIRROR_URL, out, 5.0, progress=None)
    assert tree_digest(out) == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw"]


@pytest.fixture
def http_mirror():
    """The offline mirror served over real http on a free local port."""
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(MIRROR))
    handler.log_message = lambda *args: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def test_http_takes_the_same_path_as_file_urls(tmp_path, http_mirror):
    lines = []
    fetch_ycb(OBJECTS[:1], f"{http_mirror}/ycb", tmp_path / "http", 5.0, progress=lines.append)
    fetch_ycb(OBJECTS[:1], YCB_MIRROR_URL, tmp_path / "file", 5.0, progress=None)
    http_files, file_files = tree_digest(tmp_path / "http"), tree_digest(tmp_path / "file")
    del http_files["manifest.json"], file_files["manifest.json"]  # they differ only in the URL
    assert http_files == file_files
    assert len(lines) == 1 and OBJECTS[0] in lines[0]


def test_http_404_names_the_url(tmp_path, http_mirror):
    with pytest.raises(AssetError, match=r"HTTP 404") as info:
        fetch_robotiq(f"{http_mirror}/robotiq", "0" * 40, tmp_path / "raw", 5.0, progress=None)
    assert f"{http_mirror}/robotiq/{'0' * 40}.tar.gz" in str(info.value)
    assert_no_output(tmp_path / "raw")


def test_unknown_object_id_lists_valid_ids(tmp_path):
    with pytest.raises(ConfigError, match="unknown YCB object id '999_unicorn'") as info:
        fetch_ycb(["061_foam_brick", "999_unicorn"], YCB_MIRROR_URL, tmp_path / "raw", 5.0, progress=None)
    assert "037_scissors" in str(info.value)
    assert not (tmp_path / "raw").exists()


@pytest.mark.parametrize(
    "url",
    ["http://127.0.0.1:9", "file:///nonexistent/dqpipe-mirror/ycb"],
    ids=["closed-port", "missing-file"],
)
def test_unreachable_url_names_it_and_the_mirror_fix(tmp_path, url):
    out = tmp_path / "data" / "raw"
    with pytest.raises(AssetError) as info:
        fetch_ycb(OBJECTS, url, out, 2.0, progress=None)
    message = str(info.value)
    assert f"{url}/google/{OBJECTS[0]}_google_16k.tgz" in message
    assert "assets.ycb_base_url=file://" in message and "\n" not in message
    assert_no_output(out)


def test_url_without_scheme_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="assets.robotiq_base_url"):
        fetch_robotiq("/work/shared/assets/robotiq", COMMIT, tmp_path / "raw", 5.0, progress=None)


@pytest.mark.parametrize("commit", ["master", "v1.0", COMMIT[:12], COMMIT.upper(), f"{COMMIT}x"])
def test_a_commit_that_is_not_a_full_sha_is_refused_before_any_download(tmp_path, commit):
    # Regression: a branch or tag name passed, and fetched whatever the ref pointed at that day.
    assets = AssetsParams(ycb_base_url=YCB_MIRROR_URL, robotiq_base_url=ROBOTIQ_MIRROR_URL, robotiq_commit=commit)
    with pytest.raises(ConfigError, match="assets.robotiq_commit=.* use the full 40-hex-digit sha in lowercase") as info:
        fetch_all(assets, OBJECTS, tmp_path / "raw", tmp_path / "robotiq", progress=None)
    assert "\n" not in str(info.value)
    assert not (tmp_path / "raw").exists() and not (tmp_path / "robotiq").exists()


@pytest.mark.parametrize("content", ["garbage", "truncated"])
def test_corrupt_archive_is_named_and_old_output_survives(tmp_path, content):
    archive = tmp_path / "mirror" / "google" / f"{OBJECTS[0]}_google_16k.tgz"
    archive.parent.mkdir(parents=True)
    real = (MIRROR / "ycb" / "google" / archive.name).read_bytes()
    archive.write_bytes(b"<html>not found</html>" if content == "garbage" else real[: len(real) // 2])
    out = tmp_path / "out" / "raw"
    fetch_ycb(OBJECTS[1:], YCB_MIRROR_URL, out, 5.0, progress=None)  # an older, complete output
    before = tree_digest(out)

    with pytest.raises(AssetError, match="corrupt") as info:
        fetch_ycb(OBJECTS, f"file://{tmp_path / 'mirror'}", out, 5.0, progress=None)
    assert archive.name in str(info.value)
    assert tree_digest(out) == before  # the failed run replaced nothing
    assert [p.name for p in out.parent.iterdir()] == ["raw"]


def _member(name: str, kind: bytes, linkname: str = "") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, linkname
    return info


@pytest.mark.parametrize(
    "extra_files, extra_members",
    [
        ({"../evil": b"escaped"}, []),
        ({"/tmp/dqpipe-fetch-evil": b"absolute"}, []),
        ({}, [_member("061_foam_brick/google_16k/link", tarfile.SYMTYPE, "../../../evil")]),
        ({}, [_member("061_foam_brick/google_16k/hard", tarfile.LNKTYPE, "/etc/passwd")]),
    ],
    ids=["dotdot", "absolute", "symlink", "hardlink"],
)
def test_path_traversal_is_refused(tmp_path, extra_files, extra_members):
    object_id = "061_foam_brick"
    base = crafted_mirror(tmp_path, object_id, {**ycb_files(object_id), **extra_files}, extra_members)
    out = tmp_path / "out" / "raw"
    with pytest.raises(AssetError, match="refusing to extract"):
        fetch_ycb([object_id], base, out, 5.0, progress=None)
    assert not (tmp_path / "evil").exists() and not (tmp_path / "out" / "evil").exists()
    assert not Path("/tmp/dqpipe-fetch-evil").exists()
    assert_no_output(out)


def test_missing_texture_named_in_mtl(tmp_path):
    object_id = "037_scissors"
    files = ycb_files(object_id, mtl=b"newmtl m\nmap_Kd texture_map.png\n")  # holds only the .jpg
    out = tmp_path / "out" / "raw"
    with pytest.raises(AssetError, match=r"texture 'texture_map.png' named in 037_scissors/google_16k/textured.mtl"):
        fetch_ycb([object_id], crafted_mirror(tmp_path, object_id, files), out, 5.0, progress=None)
    assert_no_output(out)


def test_archive_without_textured_obj(tmp_path):
    object_id = "037_scissors"
    files = ycb_files(object_id)
    del files[f"{object_id}/google_16k/textured.obj"]
    out = tmp_path / "out" / "raw"
    with pytest.raises(AssetError, match=r"no non-empty 037_scissors/google_16k/textured.obj"):
        fetch_ycb([object_id], crafted_mirror(tmp_path, object_id, files), out, 5.0, progress=None)
    assert_no_output(out)


def test_robotiq_archive_without_xacro(tmp_path):
    make_tgz(tmp_path / "mirror" / f"{COMMIT}.tar.gz", {f"robotiq-{COMMIT}/README.md": b"empty"})
    out = tmp_path / "out" / "raw"
    with pytest.raises(AssetError, match=r"cfg/\*\.xacro"):
        fetch_robotiq(f"file://{tmp_path / 'mirror'}", COMMIT, out, 5.0, progress=None)
    assert_no_output(out)


def test_mtl_texture_names_take_the_last_token():
    mtl = "newmtl a\nmap_Kd -s 1 1 1 tex/a.png\nmap_Ka ambient.png\nnewmtl b\nmap_Kd tex/a.png\nmap_Kd b.jpg  \n"
    assert mtl_textures(mtl) == ["tex/a.png", "b.jpg"]


# --- the stage entry point, as DVC runs it ------------------------------------------------------


def run_stage_script(tmp_path: Path, edit) -> subprocess.CompletedProcess:
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    edit(params)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    return subprocess.run(
        [sys.executable, str(REPO / "stages" / "fetch.py"), "--params", "params.yaml"],
        cwd=tmp_path, capture_output=True, text=True, timeout=60,
    )


def use_mirror(params: dict) -> None:
    params["assets"]["ycb_base_url"] = YCB_MIRROR_URL
    params["assets"]["robotiq_base_url"] = ROBOTIQ_MIRROR_URL
    params["objects"].update(pretrain=OBJECTS[0], train=[OBJECTS[0]], held_out=[OBJECTS[1]])
    params["assets"]["objects"] = list(OBJECTS)  # what the stage fetches (all: the 15 of the catalogue)


def test_stage_with_bad_params_prints_one_error_line(tmp_path):
    result = run_stage_script(tmp_path, lambda p: p["assets"].update(timeout_s=-1))
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("error: assets.timeout_s=-1")
    assert not (tmp_path / "data").exists()


def test_stage_with_unreachable_mirror_prints_one_error_line(tmp_path):
    def edit(params):
        use_mirror(params)
        params["assets"]["ycb_base_url"] = f"file://{tmp_path}/no-such-mirror"

    result = run_stage_script(tmp_path, edit)
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("error: cannot download file://")
    assert "Traceback" not in result.stderr


def test_stage_fetches_from_mirror(tmp_path):
    result = run_stage_script(tmp_path, use_mirror)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "data/ycb/raw" / OBJECTS[1] / "google_16k" / "textured.obj").is_file()
    assert (tmp_path / "data/robotiq/raw" / f"robotiq-{COMMIT}").is_dir()
    assert result.stdout.count("fetch: ") == 3  # one progress line per archive
