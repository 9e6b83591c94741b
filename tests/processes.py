"""The live processes of a process group, for tests that stop a stage and check that nothing of it is left running
(a module beside them, importable however pytest is started)."""

from __future__ import annotations

import time
from pathlib import Path


def group_processes(group: int) -> list[int]:
    """The pids of the live processes of process group ``group`` (from /proc). Zombies are not counted: an ended
    process whose parent ended first waits for init to reap it, here up to ~2 s later."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == group and fields[0] != "Z":
            pids.append(int(stat.parent.name))
    return pids


def wait_until_group_ends(group: int, timeout_s: float = 5.0) -> list[int]:
    """``group_processes(group)`` once it is empty, or when ``timeout_s`` has passed (then not empty)."""
    deadline = time.monotonic() + timeout_s
    while (left := group_processes(group)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return left
