"""Where a training stage's resumable checkpoint lies: ``checkpoint/`` in its run folder (``model.zip``,
``replay_buffer.pkl``, ``rng.pt``, ``state.json``), written whole beside the last one and swapped in
(:func:`dqpipe.io.atomic_dir`). Light on imports: ``python -m dqpipe.progress`` reads it too."""

from __future__ import annotations

import json
from pathlib import Path

from dqpipe.io import completed_dir


def latest_checkpoint(checkpoint_dir: Path) -> tuple[Path, dict] | None:
    """(the folder, its parsed state.json) of the last complete checkpoint at ``checkpoint_dir``, or None."""
    folder = completed_dir(checkpoint_dir)
    if folder is None or not (folder / "state.json").exists():
        return None
    return folder, json.loads((folder / "state.json").read_text())
