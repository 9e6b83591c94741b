"""Per-episode tables as CSV: the columns are the union of the rows' keys, in first-seen order; and a finished run's."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from dqpipe.errors import ConfigError
from dqpipe.io import write_text_atomic


def write_rows_csv(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` (dicts) as a CSV atomically; missing values are left empty."""
    columns = list(dict.fromkeys(key for row in rows for key in row))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, buffer.getvalue())


RUN_EPISODES = Path("metrics") / "eval_episodes.csv"
"""A run folder's per-episode evaluation table (a run of ``results/*/runs/``, or one ``scripts/exp-export`` wrote)."""


def read_run_episodes(run_dir: Path) -> list[dict[str, str]]:
    """The rows of ``run_dir``'s :data:`RUN_EPISODES`, values as the CSV holds them (strings); a ConfigError that
    names the fix where the folder is no finished run."""
    path = Path(run_dir) / RUN_EPISODES
    try:
        with path.open(newline="") as handle:
            return list(csv.DictReader(handle))
    except OSError:
        raise ConfigError(f"{path} not found: pass folders of finished runs (results/paper-budget/runs/*/, or "
                          "scripts/exp-export's)") from None
