"""The run scripts' list handling (scripts/grid-run), without training: a bad budget fails each run at once."""

import os
import subprocess
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_grid_run_starts_one_run_per_line_even_with_trailing_blanks():
    """A list line ending in a blank (scripts/short-ablation's empty overrides) once made xargs -L glue it to the
    next line, so two runs started as one with the next run's name taken for a profile."""
    names = [f"test-grid-{uuid.uuid4().hex[:8]}-{i}" for i in range(2)]
    lines = "".join(f"{name} learn seed={i} \n" for i, name in enumerate(names))
    try:
        result = subprocess.run([str(ROOT / "scripts" / "grid-run"), "no-such-budget"], input=lines, text=True,
                                capture_output=True, env={**os.environ, "JOBS": "1"}, timeout=60)
        assert result.returncode == 0, result.stderr
        for name in names:
            assert f"grid-run: {name} FAILED (exit 2" in result.stdout
            assert "budget 'no-such-budget' is not short or paper" in (ROOT / "runs" / f"{name}.log").read_text()
    finally:
        for name in names:
            (ROOT / "runs" / f"{name}.log").unlink(missing_ok=True)
