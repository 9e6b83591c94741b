import os

import pytest

from dqpipe.io import (
    atomic_dir,
    completed_dir,
    remove_unfinished_dirs,
    write_json_atomic,
    write_text_atomic,
)


def test_atomic_files_and_folders_get_ordinary_permissions(tmp_path):
    """Regression: mkstemp/mkdtemp made outputs 0600/0700, unreadable for other users of a shared cache."""
    mask = os.umask(0o022)
    try:
        write_json_atomic(tmp_path / "a.json", {"x": 1})
        with atomic_dir(tmp_path / "folder") as staging:
            (staging / "inside.txt").write_text("ok")
    finally:
        os.umask(mask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "folder").stat().st_mode & 0o777 == 0o755


def test_a_failed_write_leaves_the_old_output_and_no_temporary(tmp_path):
    write_text_atomic(tmp_path / "out.txt", "old")
    with pytest.raises(RuntimeError):
        with atomic_dir(tmp_path / "dir") as staging:
            (staging / "half.txt").write_text("half")
            raise RuntimeError("killed")
    assert not (tmp_path / "dir").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    assert (tmp_path / "out.txt").read_text() == "old"


def test_a_kill_at_any_point_of_a_folder_swap_leaves_the_last_complete_folder(tmp_path):
    target = tmp_path / "checkpoint"
    assert completed_dir(target) is None
    with atomic_dir(target) as staging:
        (staging / "step").write_text("1")
    assert completed_dir(target) == target
    # A kill between the swap's two renames: only the old copy is left, beside the new one's temporary.
    os.replace(target, tmp_path / ".checkpoint.old")
    (tmp_path / ".checkpoint.abc123.tmp").mkdir()
    assert (completed_dir(target) / "step").read_text() == "1"
    # The next write clears what the kill left: its temporaries (one writer at a time) and the old copy.
    remove_unfinished_dirs(target)
    with atomic_dir(target) as staging:
        (staging / "step").write_text("2")
    assert (completed_dir(target) / "step").read_text() == "2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint"]


@pytest.mark.parametrize("name", [".", "..", "/"])
def test_a_folder_with_no_name_of_its_own_is_refused_before_anything_is_written(tmp_path, monkeypatch, name):
    """Regression: ``atomic_dir(".")`` (e.g. ``stages/report.py --out-dir .``) did the work, then failed in the swap
    (an empty name), lost the result and left its temporary folder beside the user's files."""
    from dqpipe.errors import DqpipeError

    monkeypatch.chdir(tmp_path)
    (tmp_path / "keep.txt").write_text("mine")
    with pytest.raises(DqpipeError, match="not a folder of its own"):
        with atomic_dir(name):
            raise AssertionError("the body must not run")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]
