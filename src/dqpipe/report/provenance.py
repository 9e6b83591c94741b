"""Provenance: the git revision and the DVC lock's hashes of the inputs."""

from __future__ import annotations

import hashlib
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path

import yaml

from dqpipe.config import yaml_line
from dqpipe.errors import AssetError


# ---------------------------------------------------------------------------------------------------------------
# Provenance: git revision and the DVC lock's hashes of the inputs.

def git_revision(repo_root: Path, outputs: Sequence[str] = ("dvc.lock", "metrics", "reports")) -> dict:
    """``{"commit": sha or None, "dirty": bool or None}`` of the checkout at ``repo_root``.

    ``dirty`` counts changes to tracked files other than ``outputs``: during ``dvc repro`` the lock and the
    git-tracked metrics are rewritten by the stages themselves, which is not an uncommitted code change.
    """
    def git(*args):
        return subprocess.run(["git", "-C", str(repo_root), *args], capture_output=True, text=True, timeout=30)
    try:
        head = git("rev-parse", "HEAD")
        if head.returncode != 0:
            return {"commit": None, "dirty": None}
        status = git("status", "--porcelain", "--untracked-files=no", "--", ".", *(f":(exclude){o}" for o in outputs))
    except (OSError, subprocess.TimeoutExpired):
        return {"commit": None, "dirty": None}
    return {"commit": head.stdout.strip(), "dirty": bool(status.stdout.strip()) if status.returncode == 0 else None}


def _md5(path: Path) -> str:
    digest = hashlib.md5()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def lock_hashes(lock_path: Path, eval_json: Path, wanted: Sequence[str] = ("models/finetune", "metrics/eval.json")) -> list[dict]:
    """The md5 that ``dvc.lock`` records for each ``wanted`` path.

    Looked up first among the ``evaluate`` stage's deps and outs (the inputs this report's numbers came
    from), else among any stage's outs. Each item: ``{path, md5, role, matches}``; ``matches`` says whether
    ``metrics/eval.json`` on disk still has the recorded hash (None for folders). Empty without a lock.
    """
    lock_path = Path(lock_path)
    if not lock_path.exists():
        return []
    # Read before the report writes anything: a bad lock leaves the old report as it was.
    fix = f"restore it (git checkout -- {lock_path}), or pass --lock another lock file"
    try:
        lock = yaml.safe_load(lock_path.read_text()) or {}
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise AssetError(f"{lock_path} is not valid YAML{yaml_line(exc)}: {fix}") from None
    stages_ = (lock.get("stages") or {}) if isinstance(lock, Mapping) else None
    if not isinstance(stages_, Mapping) or not all(isinstance(s, Mapping) for s in stages_.values() if s):
        raise AssetError(f"{lock_path} is not a DVC lock file (no stages mapping): {fix}")
    candidates = [("evaluate", role) for role in ("deps", "outs")]
    candidates += [(name, "outs") for name in stages_ if name != "evaluate"]
    found = []
    for path in wanted:
        for stage, role in candidates:
            items = (stages_.get(stage) or {}).get(role) or ()
            item = next((i for i in items if isinstance(i, Mapping) and i.get("path") == path), None)
            if item is None:
                continue
            matches = None
            if path == "metrics/eval.json" and Path(eval_json).is_file():
                matches = _md5(Path(eval_json)) == item.get("md5")
            found.append({"path": path, "md5": item.get("md5"), "role": f"{stage} {role[:-1]}", "matches": matches})
            break
    return found
