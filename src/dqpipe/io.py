"""Atomic output: a killed stage never leaves a file or folder that looks finished."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from dqpipe.errors import DqpipeError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _tmp_sibling(path: Path, suffix: str = "") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f"{suffix}.tmp", dir=path.parent)
    os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; the output should look like any file
    os.close(fd)
    return Path(name)


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to a temporary sibling of ``path``, then rename it into place."""
    path = Path(path)
    tmp = _tmp_sibling(path)
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str | Path, data) -> None:
    """JSON with sorted keys and a trailing newline, written atomically."""
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder; on success it replaces ``path``, on error it is removed.

    The old ``path`` (if any) survives until the new one is complete. A ``path`` with no name of its own (``.``,
    ``..``, ``/``) is refused before anything is written (regression: ``.`` failed only after the work, in the swap,
    and left its temporary folder).
    """
    path = Path(path)
    if path.name in ("", ".", ".."):
        raise DqpipeError(f"output folder {str(path)!r} is not a folder of its own (it would be replaced whole): "
                          "give a named folder, e.g. reports/")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    tmp.chmod(0o777 & ~_umask())  # mkdtemp makes 0700; the output should look like any folder
    try:
        yield tmp
        _swap_into(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def remove_unfinished_dirs(path: str | Path) -> None:
    """Delete the temporary folders that killed :func:`atomic_dir` writes to ``path`` left beside it (an error
    removes its own). Only for a ``path`` that one process writes at a time."""
    path = Path(path)
    for unfinished in path.parent.glob(f".{path.name}.*.tmp"):
        shutil.rmtree(unfinished, ignore_errors=True)


def _old_copy(path: Path) -> Path:
    return path.with_name(f".{path.name}.old")


def completed_dir(path: str | Path) -> Path | None:
    """The folder :func:`atomic_dir` last completed at ``path``: ``path``, else its old copy (a kill between the
    swap's two renames leaves only that), else None."""
    path = Path(path)
    return next((candidate for candidate in (path, _old_copy(path)) if candidate.is_dir()), None)


def _swap_into(new: Path, path: Path) -> None:
    """Rename the complete folder ``new`` (a sibling of ``path``) to ``path``; the old ``path`` is renamed away
    first and deleted last."""
    old = _old_copy(path)
    if path.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(path, old)
    os.replace(new, path)
    shutil.rmtree(old, ignore_errors=True)  # also one a kill left between the renames


def replace_dir(source: str | Path, path: str | Path) -> None:
    """Move the folder ``source`` to ``path``, replacing ``path`` whole (a copy where they are on different file
    systems). The old ``path`` survives until the new one is complete, as with :func:`atomic_dir`."""
    source, path = Path(source), Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    incoming = path.with_name(f".{path.name}.incoming")
    shutil.rmtree(incoming, ignore_errors=True)
    shutil.move(str(source), str(incoming))
    _swap_into(incoming, path)
